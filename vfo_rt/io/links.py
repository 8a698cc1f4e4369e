"""MAVLink links that never block: the service's I/O edge.

Each link pairs one small non-blocking transport with one pymavlink `MAVLink` object (`link.mav`),
which parses what arrives and encodes what we send. mavutil's connection classes are not used: they
print, sleep while a TCP peer is down and keep only one UDP peer.

URL forms (pymavlink's spelling; HOST may be a name, an IPv4 address or `[IPv6]`):
  tcp:HOST:PORT       client; non-blocking connect, reconnects every 0.5 s while the peer is down
  tcpin:HOST:PORT     server; several clients at once, sends go to all of them
  udpin:HOST:PORT     bind (`udp:` is an alias); sends go to every peer heard from in the last 10 s
  udpout:HOST:PORT    send to HOST:PORT from an ephemeral port, replies are read on that port
  /dev/DEVICE[,BAUD]  serial (pyserial; any absolute path); also serial:DEVICE[:BAUD]; reopened
                      when it disappears

Every I/O error is counted and turns into "disconnected"/"dropped", never an exception: the control
loop must keep its rate whatever the vehicle or the ground stations do. poll() and send() take no
lock and make one syscall per socket when there is nothing to do.

Observers (LinkObserver: a .tlog writer, a test) are told every frame that went out or came in,
as bytes on the wire with a Unix time stamp, and the link's close(). Signing is a property of
the link (set_signing): the key and the checks live in vfo_rt.mavlink.signing.

Parsing is pymavlink's robust parser: garbage comes back as BAD_DATA, which we count and drop. Its
limit: a stray 0xFD/0xFE byte in a byte stream (TCP, serial) is taken as a frame start and the
bogus frame may swallow the valid frame that follows (UDP is safe: we resync per datagram).
"""

from __future__ import annotations

import errno
import logging
import os
import select
import socket
import termios
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vfo_rt.mavlink import signing as _signing

MAVLinkMessage = mavlink.MAVLink_message
log = logging.getLogger("vfo_rt.io.links")

RECONNECT_S = 0.5  # retry interval for tcp clients and serial devices
CONNECT_TIMEOUT_S = 3.0  # a SYN nobody answers would otherwise hang in the kernel for ~2 min
UDP_PEER_TTL_S = 10.0  # a udpin peer silent this long gets no more replies
TCP_MAX_CLIENTS = 8
RX_CHUNK = 65536
FORMS = (
    "tcp:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT (or udp:), udpout:HOST:PORT, "
    "/dev/DEVICE[,BAUD] (any absolute path) or serial:DEVICE[:BAUD]; HOST may be [IPv6]"
)
_EMPTY_FRAME_LEN = mavlink.HEADER_LEN_V1 + 2  # the parser's idle "expected_length"
_HAS_EPOLL = hasattr(select, "epoll")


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
    thread that polls and sends (the control loop): keep it short and never raise."""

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
        self.link._last_tx_ok = self.link.send_bytes(buf, self.link._to)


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
        self._now = 0.0  # time of the last poll(); send() has no clock of its own
        self._closed = False
        self._ever_connected = False
        self._last_tx_ok = False
        self._to: Any = None  # the one peer the frame being sent goes to (None: all)
        self._announce = False
        self._rxview = memoryview(bytearray(RX_CHUNK))  # reused by every read: no per-poll alloc
        # The log tells each change of state once, never each retry: reasons told while down.
        self._told: set[str] = set()
        self._down_since: float | None = None  # time.monotonic() when it went down

    # --- public API ------------------------------------------------------------------------------
    def fileno(self) -> int | None:
        """An fd that turns readable when poll() has work; None while nothing can arrive."""
        return None

    @property
    def peers(self) -> list[Any]:
        """Addresses we currently talk to (udpin: live peers, tcpin: clients)."""
        return []

    def add_observer(self, observer: LinkObserver) -> None:
        self._observers.append(observer)

    def remove_observer(self, observer: LinkObserver) -> None:
        self._observers.remove(observer)

    def set_signing(self, signing: Any) -> None:
        """Sign what this link sends and check what it receives with `signing` (a
        MAVLinkSigning, see vfo_rt.mavlink.signing.make_signing); None switches it off."""
        self.signing = signing
        self.mav.signing = signing if signing is not None else mavlink.MAVLinkSigning()

    def poll(self, now_s: float, max_bytes: int = RX_CHUNK) -> list[MAVLinkMessage]:
        """Read and parse what has arrived (about max_bytes at most) and drive reconnects.

        Never blocks, never raises on I/O errors. `now_s` is the caller's clock: it times the
        reconnect backoff and the udpin peer expiry. on_connect runs here, after the read.
        """
        self._now = now_s
        out: list[MAVLinkMessage] = []
        if not self._closed:
            self._poll(now_s, max_bytes, out)
            if out and self._observers:
                t = time.time()
                for m in out:
                    buf = m.get_msgbuf()
                    for obs in self._observers:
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
            self.mav.send(msg)  # packs, then calls _MavWriter.write -> send_bytes
        finally:
            self._to = None
        return self._last_tx_ok

    def send_bytes(self, data: bytes, to: Any = None) -> bool:
        if self._closed:
            ok = False
        else:
            # One argument when it goes to all: subclasses written before `to` keep working.
            ok = self._write(data) if to is None else self._write(data, to)
        if ok:
            self.stats.tx_msgs += 1
            self.stats.tx_bytes += len(data)
            if self._observers:
                t = time.time()
                for obs in self._observers:
                    obs.frame_sent(self, data, t)
        else:
            self.stats.tx_dropped += 1
        return ok

    def close(self) -> None:
        first = not self._closed
        self._closed = True
        self.connected = False
        self._close_transport()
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
        msgs = mav.parse_buffer(data)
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
class _RetryingStreamLink(Link):
    """A single stream that can go away and be re-established (tcp client, serial device)."""

    _cannot = "cannot connect"  # the log's words for a failed attempt

    def __init__(self, url: str, source_system: int, source_component: int) -> None:
        super().__init__(url, source_system, source_component)
        self._st: _Stream | None = None
        self._next_try = float("-inf")

    def fileno(self) -> int | None:
        return self._st.obj.fileno() if self._st is not None else None

    @property
    def peers(self) -> list[Any]:
        return [self._st.peer] if self._st is not None else []

    def _poll(self, now_s: float, max_bytes: int, out: list[MAVLinkMessage]) -> None:
        st = self._st
        if st is None:
            if not self._progress_connect(now_s) or self._st is None:
                return
            st = self._st
        try:
            if st.pending:
                st.flush()
            total = 0
            while total < max_bytes:
                want = min(RX_CHUNK, max_bytes - total)
                data = self._read(st, want)
                n = len(data)
                if n == 0:
                    self._lost("peer closed the connection")
                    return
                total += n
                self._feed(st.mav, data, st.peer, out)
                if n < want:  # short read: drained, skip the extra EAGAIN syscall
                    return
        except BlockingIOError:
            pass
        except OSError as e:
            self._lost(e)

    def _write(self, data: bytes, to: Any = None) -> bool:
        st = self._st
        if st is None:
            return False
        try:
            return st.put(data)
        except OSError as e:
            self._lost(e)
            return False

    def _lost(self, why: BaseException | str) -> None:
        was_up = self.connected
        self._error(why)
        self._close_transport()
        self.connected = False
        self._next_try = self._now + RECONNECT_S
        self._tell_down(str(why), was_up)

    def _tell_down(self, why: str, was_up: bool) -> None:
        if was_up or self._down_since is None:  # lost, or the first attempt failed
            self._told = {why}
            self._down_since = time.monotonic()
            log.warning("link %s: %s (%s); retrying every %g s", self.url,
                        "lost" if was_up else self._cannot, why, RECONNECT_S)
        elif why not in self._told:  # a new reason while down: said once, like the first
            self._told.add(why)
            log.info("link %s: still down (%s)", self.url, why)

    def _tell_up(self) -> None:
        since, self._down_since = self._down_since, None
        self._told.clear()
        if since is None:
            log.info("link %s: connected", self.url)
        else:
            word = "back" if self._ever_connected else "connected"
            log.info("link %s: %s after %.1f s", self.url, word, time.monotonic() - since)

    def _progress_connect(self, now_s: float) -> bool:
        """Advance (re)connection; True when self._st is usable now."""
        raise NotImplementedError

    def _read(self, st: _Stream, n: int) -> Any:
        """Up to n bytes (empty = the peer hung up); raises BlockingIOError when none."""
        raise NotImplementedError


class TcpClientLink(_RetryingStreamLink):
    def __init__(
        self, url: str, family: int, addr: tuple, source_system: int, source_component: int
    ) -> None:
        super().__init__(url, source_system, source_component)
        self._family = family
        self._addr = addr
        self._sock: socket.socket | None = None  # connecting or connected
        self._connect_deadline: float | None = None
        self._start_connect()  # get the SYN out now; completion is seen by poll()

    def _start_connect(self) -> None:
        s = socket.socket(self._family, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small frames at high rate
        self._sock = s
        self._connect_deadline = None
        err = s.connect_ex(self._addr)
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            self._lost(OSError(err, os.strerror(err)))

    def _progress_connect(self, now_s: float) -> bool:
        if self._sock is None:
            if now_s < self._next_try:
                return False
            self._start_connect()
            if self._sock is None:
                return False
        s = self._sock
        if self._connect_deadline is None:
            self._connect_deadline = now_s + CONNECT_TIMEOUT_S
        try:
            _, writable, _ = select.select([], [s], [], 0)
        except (OSError, ValueError) as e:
            self._lost(e)
            return False
        if not writable:
            if now_s > self._connect_deadline:
                self._lost(f"no answer within {CONNECT_TIMEOUT_S:g} s")
            return False
        err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self._lost(OSError(err, os.strerror(err)))
            return False
        try:
            # Linux "self-connect": with no listener on a port inside the ephemeral range, the
            # kernel may pick that very port for us and the socket connects to itself.
            if s.getsockname() == s.getpeername():
                self._lost("connected to itself (no listener)")
                return False
        except OSError as e:
            self._lost(e)
            return False
        _reset_parser(self.mav)
        self._st = _Stream(s.send, self.mav, self._addr, s)
        self._connected_now()
        return True

    def _read(self, st: _Stream, n: int) -> Any:
        return self._rxview[: st.obj.recv_into(self._rxview, n)]

    def _close_transport(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._st = None


class SerialLink(_RetryingStreamLink):
    """pyserial opens and configures the tty (O_NONBLOCK); I/O then goes straight to the fd,
    because pyserial's read() adds a select() per call and its write() spins on EAGAIN."""

    _cannot = "cannot open"

    def __init__(
        self, url: str, device: str, baud: int, source_system: int, source_component: int
    ) -> None:
        super().__init__(url, source_system, source_component)
        self.device = device
        self.baud = baud
        self._ser: serial.Serial | None = None
        self._progress_connect(float("-inf"))  # a missing device is not fatal: poll() retries

    def _progress_connect(self, now_s: float) -> bool:
        if now_s < self._next_try:
            return False
        ser = None
        try:
            ser = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
            fd = ser.fileno()
            # pyserial leaves VMIN=0, so read() of an idle tty returns b"" exactly like a hung-up
            # one. VMIN=1 with O_NONBLOCK makes "no data" EAGAIN and leaves b"" for hang-up.
            attr = termios.tcgetattr(fd)
            attr[6][termios.VMIN], attr[6][termios.VTIME] = 1, 0
            termios.tcsetattr(fd, termios.TCSANOW, attr)
        except (serial.SerialException, OSError, ValueError, termios.error) as e:
            if ser is not None:
                ser.close()
            self._error(e)
            self._next_try = now_s + RECONNECT_S
            self._tell_down(str(e), False)
            return False
        self._ser = ser
        _reset_parser(self.mav)
        self._st = _Stream(lambda data: os.write(fd, data), self.mav, self.device, ser)
        self._connected_now()
        return True

    def _read(self, st: _Stream, n: int) -> Any:
        return os.read(st.obj.fd, n)  # b"" = hang-up (a tty with no data raises EAGAIN instead)

    def _close_transport(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass  # the device may already be gone; the fd is released either way
        self._ser = None
        self._st = None


# ------------------------------------------------------------------------------------------------
class TcpServerLink(Link):
    """tcpin: accepts up to TCP_MAX_CLIENTS clients, each with its own parser (separate byte
    streams must not share parse state); the encoder and signing state stay on link.mav."""

    def __init__(
        self, url: str, family: int, addr: tuple, source_system: int, source_component: int
    ) -> None:
        super().__init__(url, source_system, source_component)
        self._src = (source_system, source_component)
        ls = socket.socket(family, socket.SOCK_STREAM)
        try:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # rebind right after a restart
            if family == socket.AF_INET6:
                ls.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            ls.bind(addr)
            ls.listen(TCP_MAX_CLIENTS)
            ls.setblocking(False)
        except OSError as exc:
            ls.close()
            raise LinkOpenError(url, exc) from exc
        self._listener = ls
        self.local_address = ls.getsockname()
        self._clients: dict[int, _Stream] = {}  # fd -> stream
        self._ep = select.epoll() if _HAS_EPOLL else None
        if self._ep is not None:
            self._ep.register(ls.fileno(), select.EPOLLIN)

    def fileno(self) -> int | None:
        # The epoll fd turns readable when the listener or any client is: one fd for select().
        if self._closed:
            return None
        return self._ep.fileno() if self._ep is not None else self._listener.fileno()

    @property
    def peers(self) -> list[Any]:
        return [st.peer for st in self._clients.values()]

    def _poll(self, now_s: float, max_bytes: int, out: list[MAVLinkMessage]) -> None:
        lfd = self._listener.fileno()
        if self._ep is not None:
            ready = [fd for fd, _ in self._ep.poll(0)]
        else:
            ready = [lfd, *self._clients]
        budget = max_bytes
        for fd in ready:
            if fd == lfd:
                self._accept()
                continue
            st = self._clients.get(fd)
            if st is not None and budget > 0:
                budget -= self._read_client(fd, st, budget, out)
        dead: list[tuple[int, OSError]] = []  # dropped after the loop: no dict copy per poll
        for fd, st in self._clients.items():
            if st.pending:
                try:
                    st.flush()
                except OSError as e:
                    dead.append((fd, e))
        for fd, e in dead:
            self._drop_client(fd, e)

    def _accept(self) -> None:
        while True:
            try:
                s, peer = self._listener.accept()
            except BlockingIOError:
                return
            except OSError as e:  # e.g. EMFILE: keep serving the clients we have
                self._error(e)
                return
            if len(self._clients) >= TCP_MAX_CLIENTS:
                s.close()
                self._error(f"refused {peer}: {TCP_MAX_CLIENTS} clients already")
                log.warning("link %s: %s", self.url, self.last_error)
                continue
            s.setblocking(False)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            parser = _new_mav(None, *self._src)
            self._clients[s.fileno()] = _Stream(s.send, parser, peer, s)
            if self._ep is not None:
                self._ep.register(s.fileno(), select.EPOLLIN)
            self._connected_now()
            log.info("link %s: client %s connected", self.url, _addr(peer))
            self._joined(peer)

    def _read_client(self, fd: int, st: _Stream, budget: int, out: list[MAVLinkMessage]) -> int:
        st.mav.signing = self.mav.signing  # verify with whatever signing the lead set up
        total = 0
        try:
            while total < budget:
                want = min(RX_CHUNK, budget - total)
                n = st.obj.recv_into(self._rxview, want)
                if n == 0:
                    self._drop_client(fd, None)
                    break
                total += n
                self._feed(st.mav, self._rxview[:n], st.peer, out)
                if n < want:
                    break
        except BlockingIOError:
            pass
        except OSError as e:
            self._drop_client(fd, e)
        return total

    def _drop_client(self, fd: int, why: BaseException | None) -> None:
        st = self._clients.pop(fd, None)
        if st is None:
            return
        if why is not None:
            self._error(why)
        if self._ep is not None:
            try:
                self._ep.unregister(fd)
            except OSError:
                pass  # already gone from the set
        st.obj.close()
        self.connected = bool(self._clients)
        if not self._closed:
            log.info("link %s: client %s gone%s", self.url, _addr(st.peer),
                     f" ({why})" if why is not None else "")

    def _write(self, data: bytes, to: Any = None) -> bool:
        ok = False
        for fd, st in list(self._clients.items()):
            if to is not None and st.peer != to:
                continue
            try:
                ok = st.put(data) or ok
            except OSError as e:
                self._drop_client(fd, e)
        return ok

    def _close_transport(self) -> None:
        for fd in list(self._clients):
            self._drop_client(fd, None)
        if self._ep is not None:
            self._ep.close()
        self._listener.close()


# ------------------------------------------------------------------------------------------------
class UdpLink(Link):
    """udpin (bind, reply to every live peer) and udpout (fixed destination, ephemeral port).

    MAVLink over UDP puts whole frames in each datagram, so leftover partial bytes are discarded
    per datagram (and counted as rx_bad): one truncated datagram cannot eat the next peer's frame.
    """

    def __init__(
        self,
        url: str,
        family: int,
        addr: tuple,
        listen: bool,
        source_system: int,
        source_component: int,
    ) -> None:
        super().__init__(url, source_system, source_component)
        self.listen = listen
        s = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if family == socket.AF_INET6:
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            wildcard = ("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0)
            s.bind(addr if listen else wildcard)  # udpout binds too, so recv works before a send
            s.setblocking(False)
        except OSError as exc:
            s.close()
            raise LinkOpenError(url, exc) from exc
        self._sock = s
        self.local_address = s.getsockname()
        self._dest = addr
        self._peers: dict[Any, float] = {}  # udpin: address -> last heard (poll's clock)
        self._next_expiry = 0.0
        if not listen:  # udpout is up from the start; on_connect fires at the first poll()
            self._connected_now()

    def fileno(self) -> int | None:
        return None if self._closed else self._sock.fileno()

    @property
    def peers(self) -> list[Any]:
        if not self.listen:
            return [self._dest]
        return [a for a, t in self._peers.items() if self._now - t <= UDP_PEER_TTL_S]

    def _poll(self, now_s: float, max_bytes: int, out: list[MAVLinkMessage]) -> None:
        mav, sock, view, peers = self.mav, self._sock, self._rxview, self._peers
        joined: list[Any] = []
        total = 0
        while total < max_bytes:
            try:
                n, peer = sock.recvfrom_into(view)
            except BlockingIOError:
                break
            except OSError as e:  # e.g. ICMP unreachable reported late: UDP has no "down"
                self._error(e)
                self._tell_once(logging.WARNING, f"{e} (nobody listening?); said once until "
                                "a datagram arrives")
                break
            total += n
            if self._told:
                self._told.clear()
            if self.listen:
                last = peers.get(peer)
                if last is None or now_s - last > UDP_PEER_TTL_S:
                    joined.append(peer)
                peers[peer] = now_s
            self._feed(mav, view[:n], peer, out)
            if mav.buf_index < len(mav.buf):  # truncated frame at the datagram's end
                _reset_parser(mav)
                mav.total_receive_errors += 1
                self.stats.rx_bad += 1
        if self.listen:
            if now_s >= self._next_expiry:
                self._expire(now_s)
            if joined:
                self._connected_now()
                for peer in joined:
                    log.info("link %s: peer %s heard", self.url, _addr(peer))
                    self._joined(peer)

    def _expire(self, now_s: float) -> None:
        # Cheap sweep at most once a second; also keeps the peer table from growing forever.
        self._next_expiry = now_s + 1.0
        for a in [a for a, t in self._peers.items() if now_s - t > UDP_PEER_TTL_S]:
            del self._peers[a]
            log.info("link %s: peer %s silent for %g s", self.url, _addr(a), UDP_PEER_TTL_S)
        self.connected = bool(self._peers)

    def _write(self, data: bytes, to: Any = None) -> bool:
        sock = self._sock
        if not self.listen:
            return self._sendto(sock, data, self._dest)
        if to is not None:
            t = self._peers.get(to)
            return t is not None and self._now - t <= UDP_PEER_TTL_S and self._sendto(sock, data, to)
        ok = False
        now = self._now
        for addr, t in self._peers.items():
            if now - t <= UDP_PEER_TTL_S:
                ok = self._sendto(sock, data, addr) or ok
        return ok

    def _sendto(self, sock: socket.socket, data: bytes, addr: Any) -> bool:
        try:
            sock.sendto(data, addr)
            return True
        except BlockingIOError:
            return False
        except OSError as e:
            self._error(e)
            self._tell_once(logging.WARNING, f"sending to {_addr(addr)}: {e}; said once until "
                            "a datagram arrives")
            return False

    def _close_transport(self) -> None:
        self._sock.close()


# ------------------------------------------------------------------------------------------------
def _addr(peer: Any) -> str:
    """host:port of a socket address, for the log."""
    if isinstance(peer, tuple) and len(peer) >= 2:
        return f"[{peer[0]}]:{peer[1]}" if ":" in str(peer[0]) else f"{peer[0]}:{peer[1]}"
    return str(peer)


def _bad(url: str, why: str) -> ValueError:
    return ValueError(f"bad link URL {url!r}: {why}; accepted forms: {FORMS}")


def _host_port(url: str, rest: str) -> tuple[str, int]:
    if rest.startswith("["):
        host, sep, tail = rest[1:].partition("]")
        if not sep or not tail.startswith(":"):
            raise _bad(url, "IPv6 host must look like [::1]:PORT")
        port_s = tail[1:]
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise _bad(url, "missing :PORT")
        if ":" in host:
            raise _bad(url, "put IPv6 hosts in brackets, e.g. [::1]:PORT")
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise _bad(url, f"port {port_s!r} is not 0..65535")
    return host, int(port_s)


def _resolve(url: str, host: str, port: int, kind: int, server: bool) -> tuple[int, tuple]:
    if not host:
        if not server:
            raise _bad(url, "missing host")
        host = "0.0.0.0"
    if port == 0 and not server:
        raise _bad(url, "port 0 is only valid for tcpin/udpin (pick a free port)")
    try:
        # Resolved once, here: a DNS lookup inside poll() could stall the control loop.
        family, _, _, _, addr = socket.getaddrinfo(host, port, 0, kind)[0]
    except socket.gaierror as e:
        raise _bad(url, f"cannot resolve host {host!r} ({e})") from None
    return family, addr


def _serial_target(url: str, baud: int) -> tuple[str, int]:
    if url.startswith("serial:"):
        dev = url[len("serial:") :]
        head, sep, tail = dev.rpartition(":")  # by-path names contain ':' - only digits are a baud
        if sep and tail.isdigit():
            dev, baud = head, int(tail)
    else:
        dev = url
        head, sep, tail = dev.rpartition(",")  # MAVProxy's /dev/ttyUSB0,57600
        if sep and tail.isdigit():
            dev, baud = head, int(tail)
    if not dev or baud <= 0:
        raise _bad(url, "serial needs a device path and a positive baud rate")
    return dev, baud


def open_link(url: str, *, source_system: int, source_component: int, baud: int = 115200) -> Link:
    """Open a link from a pymavlink-style URL. Raises ValueError for a malformed URL and
    LinkOpenError (an OSError naming the URL) when a server (tcpin/udpin) cannot bind; tcp
    clients and serial devices retry instead (and log it, once per change)."""
    if not (0 <= source_system <= 255 and 0 <= source_component <= 255):
        raise ValueError("source_system and source_component must be 0..255")
    ids = (source_system, source_component)
    scheme, sep, rest = url.partition(":")
    if url.startswith("/") or scheme == "serial":  # /dev/..., or a pty/socat path
        dev, b = _serial_target(url, baud)
        return SerialLink(url, dev, b, *ids)
    if not sep:
        raise _bad(url, "unknown form")
    if scheme == "tcp":
        host, port = _host_port(url, rest)
        return TcpClientLink(url, *_resolve(url, host, port, socket.SOCK_STREAM, False), *ids)
    if scheme == "tcpin":
        host, port = _host_port(url, rest)
        return TcpServerLink(url, *_resolve(url, host, port, socket.SOCK_STREAM, True), *ids)
    if scheme in ("udpin", "udp", "udpout"):
        host, port = _host_port(url, rest)
        listen = scheme != "udpout"
        family, addr = _resolve(url, host, port, socket.SOCK_DGRAM, listen)
        return UdpLink(url, family, addr, listen, *ids)
    raise _bad(url, f"unknown scheme {scheme!r}")
