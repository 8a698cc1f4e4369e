"""Crash-safe JSON persistence of small state (active mission, parameters).

Each `save` writes `<name>.json` through a temp file + fsync + os.replace + directory fsync,
after the previous good copy was made `<name>.json.bak`. So at any instant at least one of
the two is a complete document: an interrupted write leaves either the old main file or the
.bak. Each file is an envelope carrying a format version and a SHA-256 of the payload, so a
truncated or corrupt file is detected (a truncated JSON is sometimes still valid JSON).
NaN and inf round-trip (Python's json writes them as NaN/Infinity).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import tempfile
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def _digest(payload: Any) -> str:
    # Hash a canonical encoding so the check does not depend on key order or whitespace.
    canon = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(canon.encode()).hexdigest()


class StateStore:
    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, name: str) -> Path:
        if not _NAME_RE.match(name) or name.startswith("."):
            raise ValueError(f"bad state name {name!r}")
        return self.directory / f"{name}.json"

    def save(self, name: str, obj: Any) -> None:
        main = self.path(name)
        bak = main.with_name(main.name + ".bak")
        # Store what a load will give back (tuples -> lists, int keys -> str), so the digest
        # is computed over exactly that.
        payload = json.loads(json.dumps(obj, allow_nan=True))
        envelope = {"version": FORMAT_VERSION, "sha256": _digest(payload), "payload": payload}
        data = json.dumps(envelope, allow_nan=True, indent=1).encode()
        fd, tmp = tempfile.mkstemp(prefix=f".{main.name}.", suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            # Keep the last *good* copy as .bak; a corrupt main must not overwrite a good .bak.
            if self._read(main) is not None:
                os.replace(main, bak)
                self._fsync_dir()
            os.replace(tmp, main)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        self._fsync_dir()

    def load(self, name: str) -> Any | None:
        """The saved object, from the main file or else the .bak; None if neither is good."""
        main = self.path(name)
        for candidate in (main, main.with_name(main.name + ".bak")):
            found = self._read(candidate)
            if found is not None:
                if candidate is not main:
                    log.warning("state %s: main file unreadable, using backup", name)
                return found[0]
        return None

    def _read(self, path: Path) -> tuple[Any] | None:
        """(payload,) if `path` holds a complete, current-version envelope, else None (a
        1-tuple so a stored null is told apart from a bad file)."""
        try:
            env = json.loads(path.read_bytes())
        except (OSError, ValueError):
            return None
        if not isinstance(env, dict) or env.get("version") != FORMAT_VERSION:
            return None
        if "payload" not in env or env.get("sha256") != _digest(env["payload"]):
            return None
        return (env["payload"],)

    def _fsync_dir(self) -> None:
        # Makes the renames themselves durable; not possible on every platform.
        try:
            fd = os.open(self.directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)


class BackgroundSaver:
    """Writes state off the control thread: a save fsyncs, which takes tens of ms on an SD
    card. The newest value per name wins; close() writes what is still pending."""

    def __init__(self, store: StateStore) -> None:
        self.store = store
        self._pending: dict[str, Any] = {}
        self._cv = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="vfo-rt-state", daemon=True)
        self._thread.start()

    def save(self, name: str, obj: Any) -> None:
        """`obj` must not change afterwards (pass a snapshot)."""
        with self._cv:
            self._pending[name] = obj
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._closing:
                    self._cv.wait()
                if not self._pending:
                    return
                batch, self._pending = self._pending, {}
            for name, obj in batch.items():
                try:
                    self.store.save(name, obj)
                except Exception:  # a full disk must not stop the vehicle
                    log.exception("saving %s failed", name)

    def close(self, timeout_s: float = 5.0) -> None:
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._thread.join(timeout_s)
