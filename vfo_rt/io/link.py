"""The link contract: a non-blocking MAVLink transport paired with one pymavlink parser/encoder.

`Link` is what the service, the simulator and the tests talk to: poll() returns the messages that
arrived, send() encodes and queues one, flush() writes what is queued; a frame goes out whole or
not at all (`_Stream`). Every I/O error is counted and turns into "disconnected"/"dropped", never
an exception: the control loop must keep its rate whatever the peers do.

Observers (LinkObserver: a .tlog writer, a test) are told every frame that went out or came in,
as bytes on the wire with a Unix time stamp, and the link's close(). Signing is a property of
the link (set_signing): the key and the checks live in vfo_rt.mavlink.signing.

The transports are in `stream_links.py` (tcp client, tcp server, serial) and `udp_link.py`;
`links.open_link` makes one from a URL.
"""

from __future__ import annotations

import logging
import select
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vfo_rt.io import fast_decode, fast_encode
from vfo_rt.mavlink import signing as _signing

MAVLinkMessage = mavlink.MAVLink_message
log = logging.getLogger("vfo_rt.io.links")

RECONNECT_S = 0.5  # retry interval for tcp clients and serial devices
CONNECT_TIMEOUT_S = 3.0  # a SYN nobody answers would otherwise hang in the kernel for ~2 min
UDP_PEER_TTL_S = 10.0  # a udpin peer silent this long gets no more replies
TCP_MAX_CLIENTS = 8
RX_CHUNK = 65536
_EMPTY_FRAME_LEN = mavlink.HEADER_LEN_V1 + 2  # the parser's idle "expected_length"
_HAS_EPOLL = hasattr(select, "epoll")

# Moves whenever some link's fileno() or arrival_stamps may have changed (a transport opened or
# closed, stamps switched): a caller that keeps the fds it waits on looks at one number a tick.
_fd_changes = 0


def fd_changes() -> int:
    """A count that moves when any link's fileno() / arrival_stamps may have changed."""
    return _fd_changes


def _fds_changed() -> None:
    global _fd_changes
    _fd_changes += 1



@dataclass
class LinkStats:
    rx_bytes: int = 0
    rx_msgs: int = 0  # valid messages returned by poll()
    rx_bad: int = 0  # garbage runs, CRC/length errors, truncated datagrams (parser counters)
    tx_msgs: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # messages that reached no destination (down, OS buffer full, no peer)
    reconnects: int = 0  # (re)connections after the first one
    io_errors: int = 0  # OS errors other than "would block"


class LinkOpenError(OSError):
    """A server link could not bind: the OS error with the link's URL (still an OSError)."""

    def __init__(self, url: str, exc: OSError) -> None:
        super().__init__(exc.errno, exc.strerror)
        self.url = url
        self.text = f"link {url}: cannot bind: {exc}"

    def __str__(self) -> str:
        return self.text


class MAVLink(mavlink.MAVLink):
    """pymavlink's MAVLink with the signature checked before its time stamp is trusted."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        return _signing.check_signature(self.signing, msgbuf, srcSystem, srcComponent)


class LinkObserver:
    """Told what a link puts on and takes off the wire, and when it closes. Called on the
    thread that polls and sends (the control loop): keep it short and never raise. The
    per-frame hooks are called for observers whose class overrides them (a subclass that
    wants only link events costs nothing per frame)."""

    def frame_received(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        """A valid frame poll() returns, as received (signature included)."""

    def frame_sent(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        """A frame that went out; frames the link dropped (no peer, peer down) are not told."""

    def link_closed(self, link: Link) -> None:
        """The link's first close()."""

    def peer_joined(self, link: Link, peer: Any) -> None:
        """A server link (tcpin, udpin) has a new peer: a client connected, or a datagram
        came from an address not heard from lately. `peer` is one of link.peers."""


def _new_mav(writer: Any, source_system: int, source_component: int) -> MAVLink:
    mav = MAVLink(writer, source_system, source_component)
    mav.robust_parsing = True  # garbage comes back as BAD_DATA (counted, dropped), never raises
    return mav


def _reset_parser(mav: MAVLink) -> None:
    # A partial frame left from an old connection/datagram would swallow the next valid frame.
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = _EMPTY_FRAME_LEN


class _MavWriter:
    """The `file` of link.mav, so link.mav.send(msg) / link.mav.heartbeat_send(...) go out too."""

    __slots__ = ("link",)

    def __init__(self, link: Link) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        link = self.link
        if link._batch is not None:  # inside send_many: written with the others
            link._batch.append(buf)
        else:
            link._last_tx_ok = link.send_bytes(buf, link._to)


class _Stream:
    """One connected byte stream (TCP socket or tty) plus the tail of a partially written frame.

    A non-blocking write may take only part of a frame; the tail must go out before anything else,
    or the peer's parser loses sync. New frames are dropped whole while a tail is pending.
    """

    __slots__ = ("write", "mav", "peer", "pending", "obj")

    def __init__(self, write: Callable[[Any], int], mav: MAVLink, peer: Any, obj: Any) -> None:
        self.write = write
        self.mav = mav
        self.peer = peer
        self.pending = bytearray()
        self.obj = obj  # the socket / serial.Serial, kept for closing

    def flush(self) -> bool:
        """Push the pending tail; True when nothing is pending any more. Raises OSError."""
        try:
            n = self.write(self.pending)
        except BlockingIOError:
            return False
        del self.pending[:n]
        return not self.pending

    def put(self, data: bytes) -> bool:
        """Write one whole frame or nothing; False when the OS buffer is full. Raises OSError."""
        if self.pending and not self.flush():
            return False
        try:
            n = self.write(data)
        except BlockingIOError:
            return False
        if n < len(data):
            self.pending += memoryview(data)[n:]
        return True


class Link:
    """Base: counters, parsing, send path. Subclasses implement the transport."""

    def __init__(self, url: str, source_system: int, source_component: int) -> None:
        self.url = url
        self.mav: MAVLink = _new_mav(_MavWriter(self), source_system, source_component)
        self.connected = False
        self.stats = LinkStats()
        self.on_connect: Callable[[], None] | None = None
        self.last_error: str | None = None
        self.signing: Any = None  # a MAVLinkSigning from vfo_rt.mavlink.signing.make_signing
        self.local_address: Any = None  # the bound address (tcpin, udpin, udpout)
        self._observers: list[LinkObserver] = []
        # those that hear each frame (their class overrides the hook): a link whose observers
        # only want link events skips the per-frame walk and its time.time()
        self._rx_observers: list[LinkObserver] = []
        self._tx_observers: list[LinkObserver] = []
        self._now = 0.0  # time of the last poll(); send() has no clock of its own
        self._closed = False
        self._ever_connected = False
        self._last_tx_ok = False
        self._to: Any = None  # the one peer the frame being sent goes to (None: all)
        self._batch: list[bytes] | None = None  # frames packed by send_many, not yet written
        self._announce = False
        self._rxview = memoryview(bytearray(RX_CHUNK))  # reused by every read: no per-poll alloc
        # time.monotonic() at which the kernel received the newest bytes read, for transports
        # that say (arrival_stamps True: TCP client on Linux); None until then
        self.rx_stamp_s: float | None = None
        # The log tells each change of state once, never each retry: reasons told while down.
        self._told: set[str] = set()
        self._down_since: float | None = None  # time.monotonic() when it went down

    # --- public API ------------------------------------------------------------------------------
    @property
    def arrival_stamps(self) -> bool:
        """True when each read notes the kernel's receive time in rx_stamp_s, so a caller need
        not wake up on arrival to know when data came."""
        return False

    def set_arrival_stamps(self, on: bool) -> None:
        """Ask for the kernel's receive times on reads (on by default where arrival_stamps can
        be True). A caller that wakes up on arrival anyway can turn them off: each stamped
        read costs a little more than a plain one."""

    def fileno(self) -> int | None:
        """An fd that turns readable when poll() has work; None while nothing can arrive."""
        return None

    @property
    def peers(self) -> list[Any]:
        """Addresses we currently talk to (udpin: live peers, tcpin: clients)."""
        return []

    def pending_output(self) -> bool:
        """A frame's tail is waiting for the OS to take it (poll() pushes it out)."""
        return False

    def add_observer(self, observer: LinkObserver) -> None:
        self._observers.append(observer)
        self._sort_observers()

    def remove_observer(self, observer: LinkObserver) -> None:
        self._observers.remove(observer)
        self._sort_observers()

    def _sort_observers(self) -> None:
        def hears(obs: LinkObserver, hook: str) -> bool:
            return getattr(type(obs), hook) is not getattr(LinkObserver, hook)

        self._rx_observers = [o for o in self._observers if hears(o, "frame_received")]
        self._tx_observers = [o for o in self._observers if hears(o, "frame_sent")]

    def set_signing(self, signing: Any) -> None:
        """Sign what this link sends and check what it receives with `signing` (a
        MAVLinkSigning, see vfo_rt.mavlink.signing.make_signing); None switches it off."""
        self.signing = signing
        self.mav.signing = signing if signing is not None else mavlink.MAVLinkSigning()

    def poll(self, now_s: float, max_bytes: int = RX_CHUNK, readable: bool = True
             ) -> list[MAVLinkMessage]:
        """Read and parse what has arrived (about max_bytes at most) and drive reconnects.

        Never blocks, never raises on I/O errors. `now_s` is the caller's clock: it times the
        reconnect backoff and the udpin peer expiry. on_connect runs here, after the read.
        readable=False: the caller's select() just found fileno() not readable; a link with
        nothing else due then skips its read syscall (what arrives since is read next time).
        """
        self._now = now_s
        out: list[MAVLinkMessage] = []
        if not self._closed and (readable or not self._idle(now_s)):
            self._poll(now_s, max_bytes, out)
            if out and self._rx_observers:
                t = time.time()
                for m in out:
                    buf = m.get_msgbuf()
                    for obs in self._rx_observers:
                        obs.frame_received(self, buf, t)
            if self._announce:
                self._announce = False
                if self.on_connect is not None:
                    self.on_connect()
        return out

    def send(self, msg: MAVLinkMessage, to: Any = None) -> bool:
        """Pack (advances mav.seq, signs if signing is set up) and write; False when dropped.
        `to`: only to that one of `peers` (a server link's client); None: to every peer."""
        self._last_tx_ok = False
        self._to = to
        try:
            self._pack(msg)
        finally:
            self._to = None
        return self._last_tx_ok

    def send_many(self, msgs: Sequence[MAVLinkMessage], to: Any = None) -> bool:
        """send() each of msgs, in order, written in one go: one syscall (one TCP segment, one
        UDP datagram) instead of one per message, which on loopback also spares the reader a
        wake-up per frame. They go out all or none, as put() does for one frame; False when
        dropped. Observers and counters still see each frame."""
        if len(msgs) == 1:
            return self.send(msgs[0], to)
        frames: list[bytes] = []
        self._batch = frames
        try:
            for msg in msgs:
                self._pack(msg)
        finally:
            self._batch = None
        return self._send_frames(frames, to) if frames else True

    def _pack(self, msg: MAVLinkMessage) -> None:
        """Pack with link.mav (the hot messages leaner), which hands the frame to
        _MavWriter.write: written at once, or kept for send_many's one write."""
        if not fast_encode.send(self.mav, msg):
            self.mav.send(msg)

    def send_bytes(self, data: bytes, to: Any = None) -> bool:
        return self._send_frames((data,), to)

    def _send_frames(self, frames: Sequence[bytes], to: Any) -> bool:
        """Write whole frames as one write; count them and tell the observers each."""
        data = frames[0] if len(frames) == 1 else b"".join(frames)
        if self._closed:
            ok = False
        else:
            # One argument when it goes to all: subclasses written before `to` keep working.
            ok = self._write(data) if to is None else self._write(data, to)
        if ok:
            self.stats.tx_msgs += len(frames)
            self.stats.tx_bytes += len(data)
            if self._tx_observers:
                t = time.time()
                for frame in frames:
                    for obs in self._tx_observers:
                        obs.frame_sent(self, frame, t)
        else:
            self.stats.tx_dropped += len(frames)
        return ok

    def close(self) -> None:
        first = not self._closed
        self._closed = True
        self.connected = False
        self._close_transport()
        _fds_changed()
        if first:
            for obs in list(self._observers):
                obs.link_closed(self)

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url} connected={self.connected}>"

    # --- for subclasses --------------------------------------------------------------------------
    def _idle(self, now_s: float) -> bool:
        """True when _poll() would only read, nothing else being due (see poll's readable)."""
        return False

    def _poll(self, now_s: float, max_bytes: int, out: list[MAVLinkMessage]) -> None:
        raise NotImplementedError

    def _write(self, data: bytes, to: Any = None) -> bool:
        """Write to every peer, or to `to` alone (links with one peer ignore it)."""
        raise NotImplementedError

    def _close_transport(self) -> None:
        raise NotImplementedError

    def _feed(self, mav: MAVLink, data: Any, peer: Any, out: list[MAVLinkMessage]) -> None:
        """Parse received bytes with `mav`, appending valid messages (tagged `_link_peer`)."""
        self.stats.rx_bytes += len(data)
        errors = mav.total_receive_errors
        msgs = fast_decode.parse_buffer(mav, data)  # pymavlink's, hot frames decoded leaner
        if msgs:
            for m in msgs:
                if isinstance(m, mavlink.MAVLink_bad_data):
                    continue
                m._link_peer = peer
                out.append(m)
                self.stats.rx_msgs += 1
        self.stats.rx_bad += mav.total_receive_errors - errors

    def _connected_now(self) -> None:
        if self._ever_connected:
            self.stats.reconnects += 1
        if self._down_since is not None or not self._ever_connected:
            self._tell_up()
        self._ever_connected = True
        self.connected = True
        self._announce = True  # on_connect fires at the end of poll(), once per poll

    def _joined(self, peer: Any) -> None:
        for obs in self._observers:
            obs.peer_joined(self, peer)

    def _error(self, exc: BaseException | str) -> None:
        self.stats.io_errors += 1
        self.last_error = str(exc)

    # --- the log: state changes, once each -------------------------------------------------------
    def _tell_up(self) -> None:
        """Stream links (tcp client, serial) only: the server links tell their peers."""

    def _tell_once(self, level: int, what: str) -> None:
        """Log `what` about this link unless it was said already in this episode."""
        if what not in self._told:
            self._told.add(what)
            log.log(level, "link %s: %s", self.url, what)


# ------------------------------------------------------------------------------------------------


def _addr(peer: Any) -> str:
    """host:port of a socket address, for the log."""
    if isinstance(peer, tuple) and len(peer) >= 2:
        return f"[{peer[0]}]:{peer[1]}" if ":" in str(peer[0]) else f"{peer[0]}:{peer[1]}"
    return str(peer)
