"""A short scheduler slice for the loop's thread (Linux's EEVDF scheduler, custom slices).

Between deadlines the loop sleeps. When its timer fires, the CPU may be running another
normal task: a CPU-bound process, or a kernel thread (on the benchmark's VM, kdamond, the
memory monitor, runs 0.7-3 ms at a time). EEVDF lets that task finish its slice (1.4 ms by
default on two CPUs) before the woken loop runs, unless the loop's own slice is shorter: then
it preempts at once. A thread asks for its slice with sched_setattr(2), sched_runtime for a
SCHED_OTHER / SCHED_BATCH thread, no privilege needed (Linux 6.12 and later; the kernel keeps
it within 0.1-100 ms). The loop asks for the shortest while it runs: it runs ~0.2 ms a tick,
so it takes no more CPU, it only gets it sooner. Where the call is missing or refused, or the
thread runs under another policy (SCHED_FIFO from `vfo-rt run --realtime`), nothing changes.
"""

from __future__ import annotations

import ctypes
import functools
import os
import struct
import sys
from collections.abc import Iterator
from contextlib import contextmanager

SLICE_S = 0.0001  # the kernel's minimum
_SYS_SETATTR = {"x86_64": 314, "aarch64": 274, "armv7l": 380, "riscv64": 274}
_SYS_GETATTR = {"x86_64": 315, "aarch64": 275, "armv7l": 381, "riscv64": 275}
# struct sched_attr, version 1: size, policy, flags, nice, priority, runtime, deadline, period,
# util_min, util_max
_ATTR = struct.Struct("<IIQiIQQQII")
_FAIR = (0, 3)  # SCHED_OTHER, SCHED_BATCH: the policies a slice applies to


@functools.cache
def _calls() -> tuple[ctypes.CDLL, int, int] | None:
    machine = os.uname().machine if hasattr(os, "uname") else ""
    if not sys.platform.startswith("linux") or machine not in _SYS_SETATTR:
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None
    return libc, _SYS_SETATTR[machine], _SYS_GETATTR[machine]


def get_attr() -> tuple[int, ...] | None:
    """This thread's sched_attr as a tuple (the _ATTR fields), or None where unknown."""
    calls = _calls()
    if calls is None:
        return None
    libc, _, getattr_nr = calls
    buf = ctypes.create_string_buffer(_ATTR.size)
    if libc.syscall(getattr_nr, 0, buf, _ATTR.size, 0) != 0:
        return None
    return _ATTR.unpack(buf.raw)


def _set_attr(attr: tuple[int, ...]) -> bool:
    calls = _calls()
    if calls is None:
        return False
    libc, setattr_nr, _ = calls
    buf = ctypes.create_string_buffer(_ATTR.pack(_ATTR.size, *attr[1:]))
    return bool(libc.syscall(setattr_nr, 0, buf, 0) == 0)


def slice_ns() -> int | None:
    """This thread's slice in ns (0: the kernel's default), None where unknown."""
    attr = get_attr()
    return None if attr is None else attr[5]


@contextmanager
def short_slice(slice_s: float = SLICE_S) -> Iterator[bool]:
    """This thread runs with a slice of slice_s while inside (True) or as it was (False:
    unsupported, refused, or a policy other than SCHED_OTHER/SCHED_BATCH); the slice it had
    is put back on the way out."""
    before = get_attr()
    changed = False
    wanted = max(1, round(slice_s * 1e9))
    if before is not None and before[1] in _FAIR:
        changed = _set_attr((*before[:5], wanted, *before[6:]))
    try:
        # a kernel before custom slices takes the call and keeps no slice: it reads back 0
        yield changed and slice_ns() == wanted
    finally:
        if changed and before is not None:
            _set_attr(before)
