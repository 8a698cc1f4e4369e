"""One controller per state directory: an exclusive `flock` on `<state dir>/lock`.

The lock belongs to the open file, so the kernel drops it when the process ends, however it
ends; a stale lock file is harmless. The holder writes its PID and command line into the file
so that a second start can say who holds it.
"""

from __future__ import annotations

import fcntl
import os
import sys
from pathlib import Path

LOCK_NAME = "lock"


class StateDirBusy(RuntimeError):
    """Another process holds the lock: `holder` names it ("PID 123: vfo-rt run ...")."""

    def __init__(self, state_dir: Path, holder: str) -> None:
        self.state_dir = state_dir
        self.holder = holder
        super().__init__(f"state directory {state_dir} is in use by {holder}")


def _cmdline(pid: int) -> str | None:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return " ".join(a.decode(errors="replace") for a in raw.split(b"\0") if a) or None


def _holder(fd: int) -> str:
    """Who wrote the lock file (their PID and command line, as they recorded it)."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 4096).decode(errors="replace")
    first, _, rest = text.partition("\n")
    if not first.strip().isdigit():
        return "another process (it has not written its PID yet)"
    pid = int(first)
    return f"PID {pid}: {_cmdline(pid) or rest.strip() or '?'}"


class StateDirLock:
    """Held from `acquire()` until `release()` (or the process's end)."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = Path(state_dir)
        self.path = self.state_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> StateDirLock:
        """Take the lock without waiting; StateDirBusy when another process has it."""
        self.state_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise StateDirBusy(self.state_dir, holder) from None
        except OSError:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        me = " ".join(sys.argv) if sys.argv else "?"
        os.write(fd, f"{os.getpid()}\n{me}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)  # closing drops the flock

    def __enter__(self) -> StateDirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
