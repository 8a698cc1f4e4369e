"""Child processes on loopback for tests, benchmarks, reports and the demo.

A `Harness` starts `vfo-sim`, `vfo-rt run` or any `python -m` module, sends each one's output
to a log file (so no child ever blocks on a full pipe), waits for readiness lines with a
deadline, and on close stops and reaps every child it started, newest first, also on error.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

LO = "127.0.0.1"
STOP_GRACE_S = 5.0  # SIGTERM, then SIGKILL after this long
START_TIMEOUT_S = 15.0
LISTENING_TCP = r"listening on tcp:127\.0\.0\.1:(\d+)"


class HarnessError(RuntimeError):
    """A child did not start or died; the message names it and ends with its log's tail."""


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 free at the moment of asking (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LO, 0))
        return int(s.getsockname()[1])


def stop_processes(procs: Iterable[subprocess.Popen[Any]], sig: int = signal.SIGTERM,
                   timeout_s: float = STOP_GRACE_S) -> None:
    """Signal every one still running, newest first (the service before the sim, so it does
    not report a lost firmware link), so they stop in parallel; then reap each within one
    shared deadline, killing any that outlive it, and close the pipes we hold."""
    procs = list(procs)
    for p in reversed(procs):
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
    deadline = time.monotonic() + timeout_s
    for p in reversed(procs):
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout_s)
        for pipe in (p.stdin, p.stdout, p.stderr):
            if pipe is not None:
                pipe.close()


def _die_with_parent() -> None:
    # Linux: the child gets SIGTERM if its parent is SIGKILLed, so none outlive it.
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Harness:
    """The child processes of one test, benchmark, scenario or demo run; a context manager.

    cwd: the children's working directory (None: ours). log_dir: where logs go (None: a temp
    dir, removed on close). die_with_parent: children die with us even on SIGKILL (Linux;
    uses preexec_fn, so only for single-threaded callers). `stack` takes anything else to
    close (ground stations, relays), closed before the children are stopped.
    """

    def __init__(self, *, cwd: str | Path | None = None, log_dir: str | Path | None = None,
                 die_with_parent: bool = False, python: str = sys.executable) -> None:
        self.cwd = cwd
        self.python = python
        self.die_with_parent = die_with_parent
        self._own_dir = log_dir is None
        self.dir = Path(tempfile.mkdtemp(prefix="vfo-harness-")) if log_dir is None \
            else Path(log_dir)
        self.procs: list[subprocess.Popen[Any]] = []
        self.names: dict[int, str] = {}
        self.logs: dict[int, Path] = {}
        self._files: list[IO[bytes]] = []
        self.stack = contextlib.ExitStack()

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- starting ----------------------------------------------------------------------------
    def start(self, args: Sequence[str], *, name: str | None = None, log: Path | None = None,
              python: bool = True, **popen_kw: Any) -> subprocess.Popen[Any]:
        """Start `python args...` (python=False: `args` is the whole argv). Output and errors
        go to `log` (default: DIR/NAME-N.log) unless popen_kw gives stdout (e.g. a PIPE)."""
        argv = [self.python, *args] if python else list(args)
        name = name or (args[1] if len(args) > 1 and args[0] == "-m" else Path(argv[0]).name)
        env = dict(os.environ, PYTHONUNBUFFERED="1", **popen_kw.pop("env", {}))
        popen_kw.setdefault("stdin", subprocess.DEVNULL)
        if self.die_with_parent and sys.platform == "linux":
            popen_kw.setdefault("preexec_fn", _die_with_parent)
        path = None
        if "stdout" not in popen_kw:
            path = log or self.dir / f"{name.replace('/', '_')}-{len(self.procs)}.log"
            out = open(path, "wb")  # noqa: SIM115 - closed in close()
            self._files.append(out)
            popen_kw["stdout"] = out
            popen_kw.setdefault("stderr", subprocess.STDOUT)
        p = subprocess.Popen(argv, cwd=self.cwd, env=env, **popen_kw)
        self.procs.append(p)
        self.names[p.pid] = name
        if path is not None:
            self.logs[p.pid] = path
        return p

    # --- watching ----------------------------------------------------------------------------
    def output(self, p: subprocess.Popen[Any]) -> str:
        """What the child wrote so far ('' when its output goes elsewhere)."""
        try:
            return self.logs[p.pid].read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def tail(self, p: subprocess.Popen[Any], n: int = 5) -> list[str]:
        return self.output(p).splitlines()[-n:]

    def describe(self, p: subprocess.Popen[Any]) -> str:
        where = self.logs.get(p.pid)
        return f"{self.names.get(p.pid, 'child')} (pid {p.pid}{f', log {where}' if where else ''})"

    def wait_for(self, p: subprocess.Popen[Any], pattern: str | re.Pattern[str],
                 timeout_s: float = START_TIMEOUT_S) -> re.Match[str]:
        """The first match of `pattern` in the child's output; raises HarnessError when the
        child exits first or nothing matches within timeout_s."""
        rx = re.compile(pattern) if isinstance(pattern, str) else pattern
        deadline = time.monotonic() + timeout_s
        while True:
            if m := rx.search(self.output(p)):
                return m
            if p.poll() is not None:
                raise HarnessError(f"{self.describe(p)} exited with status {p.returncode} "
                                   f"before printing {rx.pattern!r}: {self.tail(p)}")
            if time.monotonic() > deadline:
                raise HarnessError(f"{self.describe(p)}: no {rx.pattern!r} within "
                                   f"{timeout_s:g} s: {self.tail(p)}")
            time.sleep(0.02)

    def check_alive(self) -> None:
        """Raise HarnessError if any child still owned has exited."""
        for p in self.procs:
            if p.poll() is not None:
                raise HarnessError(f"{self.describe(p)} exited with status {p.returncode}: "
                                   f"{self.tail(p)}")

    # --- stopping ----------------------------------------------------------------------------
    def stop(self, p: subprocess.Popen[Any], sig: int = signal.SIGTERM) -> None:
        """Stop and reap one child (its log stays readable until close)."""
        stop_processes([p], sig)
        if p in self.procs:
            self.procs.remove(p)

    def close(self) -> None:
        try:
            self.stack.close()
        finally:
            stop_processes(self.procs)
            self.procs.clear()
            for f in self._files:
                f.close()
            self._files.clear()
            if self._own_dir:
                shutil.rmtree(self.dir, ignore_errors=True)
