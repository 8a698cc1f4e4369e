"""Child-process and port helpers shared by the benchmarks, the reliability report and the
end-to-end tests (each keeps its own way of starting processes; ending them is one thing)."""

from __future__ import annotations

import signal
import socket
import subprocess
from collections.abc import Iterable


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 free at the moment of asking (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_processes(procs: Iterable[subprocess.Popen], sig: int = signal.SIGTERM,
                   timeout_s: float = 5.0) -> None:
    """Signal every one that still runs first (so they stop in parallel), then wait for each,
    killing any that outlive timeout_s, and close the pipes we hold."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.send_signal(sig)
    for p in procs:
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=timeout_s)
        for pipe in (p.stdin, p.stdout, p.stderr):
            if pipe is not None:
                pipe.close()
