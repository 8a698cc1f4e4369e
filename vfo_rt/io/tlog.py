"""MAVProxy-style telemetry logs (.tlog) of everything the service sends and receives.

Format: per message, the time it was seen as 8 bytes big-endian unsigned microseconds since the
Unix epoch, then the raw MAVLink frame exactly as on the wire (v1 or v2, signature included).
pymavlink's `mavutil.mavlink_connection("run.tlog")`, mavlogdump.py, MAVExplorer and
QGroundControl's log replay all read it.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("vfo_rt.io.tlog")

_STAMP = struct.Struct(">Q")
BUFFER_BYTES = 1 << 16
FLUSH_INTERVAL_S = 1.0  # at most this much log is lost if the process is killed


class TlogWriter:
    """Appends time-stamped frames; buffered, flushed at least every FLUSH_INTERVAL_S.

    Never raises from write_frame(): a full disk must not stop the control loop, so the first
    OS error is logged and the writer turns itself off."""

    def __init__(self, path: str | Path, append: bool = False) -> None:
        self.path = Path(path)
        self._f: Any = open(self.path, "ab" if append else "wb", buffering=BUFFER_BYTES)  # noqa: SIM115
        self._next_flush = time.monotonic() + FLUSH_INTERVAL_S

    @property
    def closed(self) -> bool:
        return self._f is None

    def write_frame(self, buf: bytes | bytearray | memoryview, t_unix_s: float | None = None) -> None:
        f = self._f
        if f is None or not buf:
            return
        t = time.time() if t_unix_s is None else t_unix_s
        try:
            f.write(_STAMP.pack(max(0, int(round(t * 1e6)))))
            f.write(buf)
            now = time.monotonic()
            if now >= self._next_flush:
                self._next_flush = now + FLUSH_INTERVAL_S
                f.flush()
        except (OSError, ValueError) as exc:
            log.warning("tlog %s: %s; logging stopped", self.path, exc)
            self._abandon()

    def flush(self) -> None:
        if self._f is not None:
            try:
                self._f.flush()
            except OSError as exc:
                log.warning("tlog %s: %s; logging stopped", self.path, exc)
                self._abandon()

    def close(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError as exc:
                log.warning("tlog %s: %s", self.path, exc)

    def _abandon(self) -> None:
        f, self._f = self._f, None
        try:
            f.close()
        except (OSError, ValueError, AttributeError):
            pass  # already broken: nothing more to save

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def hook_link(link: Any, writer: TlogWriter) -> None:
    """Log every frame `link` writes and every message its poll() returns.

    Outgoing: everything a Link sends - send(msg), link.mav.send(...), raw send_bytes() - ends
    in send_bytes(), so that one method is wrapped; frames the link dropped (no peer yet, peer
    down) are not logged, the log shows the traffic that went out. Incoming: each parsed
    message keeps its raw frame in get_msgbuf()."""
    send_bytes = link.send_bytes
    poll = link.poll

    def logged_send_bytes(data: bytes) -> bool:
        ok = send_bytes(data)
        if ok:
            writer.write_frame(data)
        return ok

    def logged_poll(now_s: float, *args: Any, **kwargs: Any) -> list[Any]:
        msgs = poll(now_s, *args, **kwargs)
        if msgs:
            t = time.time()
            for m in msgs:
                buf = m.get_msgbuf()
                if buf:
                    writer.write_frame(buf, t)
        return msgs

    link.send_bytes = logged_send_bytes
    link.poll = logged_poll


def attach_tlog(svc: Any, path: str | Path) -> TlogWriter:
    """Record a running Service's vehicle link and all its ground-station links into one .tlog.
    The log is closed after the service closes its links."""
    writer = TlogWriter(path)
    for link in (svc.vehicle, *svc.gcs):
        hook_link(link, writer)
    close = svc.close

    def close_then_log() -> None:
        try:
            close()
        finally:
            writer.close()

    svc.close = close_then_log
    log.info("recording %s", writer.path)
    return writer
