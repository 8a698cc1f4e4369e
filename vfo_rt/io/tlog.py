"""MAVProxy-style telemetry logs (.tlog) of everything the service sends and receives.

Format: per message, the time it was seen as 8 bytes big-endian unsigned microseconds since the
Unix epoch, then the raw MAVLink frame exactly as on the wire (v1 or v2, signature included).
pymavlink's `mavutil.mavlink_connection("run.tlog")`, mavlogdump.py, MAVExplorer and
QGroundControl's log replay all read it.

The writer is a LinkObserver: `record_links()` attaches it to links, which tell it every frame
that went out (frames a link dropped are not logged: the log shows the traffic that went out)
and every valid frame received.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from vfo_rt.io.links import Link, LinkObserver

log = logging.getLogger("vfo_rt.io.tlog")

_STAMP = struct.Struct(">Q")
BUFFER_BYTES = 1 << 16
FLUSH_INTERVAL_S = 1.0  # at most this much log is lost if the process is killed


class TlogWriter(LinkObserver):
    """Appends time-stamped frames; buffered, flushed at least every FLUSH_INTERVAL_S.

    Never raises from write_frame(): a full disk must not stop the control loop, so the first
    OS error is logged and the writer turns itself off."""

    def __init__(self, path: str | Path, append: bool = False) -> None:
        self.path = Path(path)
        self._f: Any = open(self.path, "ab" if append else "wb", buffering=BUFFER_BYTES)  # noqa: SIM115
        self._next_flush = time.monotonic() + FLUSH_INTERVAL_S
        self._recorded: set[Link] = set()  # links still open that this writer observes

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

    def record(self, link: Link) -> None:
        """Log what `link` sends and receives; the log closes once every recorded link has."""
        self._recorded.add(link)
        link.add_observer(self)

    def frame_received(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        self.write_frame(frame, t_unix_s)

    def frame_sent(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        self.write_frame(frame, t_unix_s)

    def link_closed(self, link: Link) -> None:
        self._recorded.discard(link)
        link.remove_observer(self)
        if not self._recorded:
            self.close()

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


def record_links(links: Iterable[Link], path: str | Path) -> TlogWriter:
    """Record the frames `links` send and receive into one .tlog; it is closed when the last
    of them closes (the service closes its links when it stops)."""
    writer = TlogWriter(path)
    for link in links:
        writer.record(link)
    log.info("recording %s", writer.path)
    return writer
