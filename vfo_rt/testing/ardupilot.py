"""ArduPilot Rover SITL for tests: locate it, start it on a free instance, stop it cleanly.

The SITL is not part of vfo-rt: CI provides it at `../shared/ardupilot/` (from the repo root),
a user may point `VFO_RT_ARDUPILOT` at their own build (a directory holding `bin/ardurover` and
`params/rover.parm`, `params/rover-skid.parm`). Tests that need it call `skip_reason()` and skip
with that text where it is absent.

Instance N serves MAVLink on TCP 5760 + 10 N (SERIAL0), 5762 + 10 N and 5763 + 10 N. It listens on
every interface; we only ever connect on 127.0.0.1. It waits for a client on SERIAL0 before its
clock starts.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

ENV_VAR = "VFO_RT_ARDUPILOT"
REPO_ROOT = Path(__file__).resolve().parents[2]
HOME = "-35.363261,149.165230,584,0"  # ArduPilot's usual SITL home (CMAC)
PORT_BASE = 5760
MAX_INSTANCE = 60  # ports 5760..6363
START_TIMEOUT_S = 15.0
STOP_TIMEOUT_S = 5.0


def sitl_dir() -> Path:
    """$VFO_RT_ARDUPILOT, else `../shared/ardupilot` from the repo root; a git worktree kept
    deeper (e.g. /work/wt/NAME) finds the same directory further up."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    for up in REPO_ROOT.parents:
        if (up / "shared" / "ardupilot").is_dir():
            return up / "shared" / "ardupilot"
    return REPO_ROOT.parent / "shared" / "ardupilot"


def binary() -> Path:
    return sitl_dir() / "bin" / "ardurover"


def default_params() -> list[Path]:
    d = sitl_dir() / "params"
    return [d / "rover.parm", d / "rover-skid.parm"]


def skip_reason() -> str | None:
    """None when the SITL can run here, else why tests that need it are skipped."""
    where = f"{sitl_dir()} (set {ENV_VAR} or provide ../shared/ardupilot)"
    exe = binary()
    if not exe.is_file():
        return f"ArduPilot Rover SITL not found: no {exe.name} in {where}"
    if not os.access(exe, os.X_OK):
        return f"ArduPilot Rover SITL {exe} is not executable"
    missing = [p.name for p in default_params() if not p.is_file()]
    if missing:
        return f"ArduPilot SITL default parameter files missing ({', '.join(missing)}) in {where}"
    return None


def serial0_port(instance: int) -> int:
    return PORT_BASE + 10 * instance


def _ports(instance: int) -> tuple[int, ...]:
    p = serial0_port(instance)
    return (p, p + 2, p + 3)


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("0.0.0.0", port))  # the SITL binds every interface
        except OSError:
            return False
    return True


def free_instance(first: int = 1) -> int:
    """An instance whose three TCP ports are free now (another test may take them later:
    start() retries on the next instance if the SITL dies at once)."""
    for n in range(first, MAX_INSTANCE):
        if all(_port_free(p) for p in _ports(n)):
            return n
    raise RuntimeError("no free ArduPilot SITL instance (TCP ports 5770..6363 all busy)")


def _listening(port: int) -> bool:
    """Whether something listens on TCP `port`, read from /proc/net/tcp: a probe connection
    would become SERIAL0's first client and start the SITL's clock before the test's own."""
    want = f":{port:04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in f.readlines()[1:]:
                cols = line.split()
                if len(cols) > 3 and cols[1].endswith(want) and cols[3] == "0A":  # LISTEN
                    return True
    return False


def _wait_port(proc: subprocess.Popen[bytes], port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ArduPilot SITL exited with code {proc.returncode} at start")
        if _listening(port):
            return
        time.sleep(0.05)
    raise RuntimeError(f"ArduPilot SITL did not open TCP {port} within {timeout_s:g} s")


@dataclass
class Sitl:
    instance: int
    port: int  # SERIAL0 TCP port on 127.0.0.1
    workdir: Path
    proc: subprocess.Popen[bytes]
    speedup: float
    log: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log = self.workdir / "sitl.log"

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL if it lingers; always reaped."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(STOP_TIMEOUT_S)
        return self.proc.returncode


@contextlib.contextmanager
def running(speedup: float = 10.0, model: str = "rover-skid", instance: int | None = None,
            extra_args: tuple[str, ...] = (), keep_dir: bool = False) -> Iterator[Sitl]:
    """Run the SITL in a scratch directory (`-w`: default parameters every start) until the
    block ends; the process is stopped and reaped and the directory removed, also on failure."""
    why = skip_reason()
    if why:
        raise RuntimeError(why)
    workdir = Path(tempfile.mkdtemp(prefix="vfo-ardupilot-"))
    sitl: Sitl | None = None
    try:
        for attempt in range(3):
            n = free_instance() if instance is None else instance
            args = [str(binary()), "-w", "--model", model, "--speedup", f"{speedup:g}",
                    "--home", HOME, "--defaults", ",".join(str(p) for p in default_params()),
                    "-I", str(n), *extra_args]
            logf = open(workdir / "sitl.log", "ab")  # noqa: SIM115 - closed below
            try:
                proc = subprocess.Popen(args, cwd=workdir, stdout=logf, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
            finally:
                logf.close()
            sitl = Sitl(n, serial0_port(n), workdir, proc, speedup)
            try:
                _wait_port(proc, sitl.port, START_TIMEOUT_S)
                break
            except RuntimeError:
                sitl.stop()
                sitl = None
                if instance is not None or attempt == 2:
                    raise
        assert sitl is not None
        yield sitl
    finally:
        if sitl is not None:
            sitl.stop()
        if not keep_dir:
            shutil.rmtree(workdir, ignore_errors=True)
