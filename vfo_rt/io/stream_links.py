"""Byte-stream links: a TCP client and a serial device that reconnect by themselves, and a TCP
server for several clients at once."""


from __future__ import annotations

import errno
import os
import select
import socket
import struct
import sys
import termios
import time
from typing import Any

import serial

from vfo_rt.io.link import (
    _HAS_EPOLL,
    CONNECT_TIMEOUT_S,
    RECONNECT_S,
    RX_CHUNK,
    TCP_MAX_CLIENTS,
    Link,
    LinkOpenError,
    MAVLinkMessage,
    _addr,
    _fds_changed,
    _new_mav,
    _reset_parser,
    _Stream,
    log,
)


class _RetryingStreamLink(Link):
    """A single stream that can go away and be re-established (tcp client, serial device)."""

    _cannot = "cannot connect"  # the log's words for a failed attempt

    def __init__(self, url: str, source_system: int, source_component: int) -> None:
        super().__init__(url, source_system, source_component)
        self._st: _Stream | None = None
        self._next_try = float("-inf")

    def fileno(self) -> int | None:
        return self._st.obj.fileno() if self._st is not None else None

    def _idle(self, now_s: float) -> bool:
        # connected with no unsent tail: _poll() would only read (connecting has no fd)
        return self._st is not None and not self._st.pending

    @property
    def peers(self) -> list[Any]:
        return [self._st.peer] if self._st is not None else []

    def pending_output(self) -> bool:
        return self._st is not None and bool(self._st.pending)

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


# Linux's receive time stamps (socket(7)): each recvmsg() carries the kernel's CLOCK_REALTIME
# receive time of the newest segment read. Not in Python's socket module; the same number on
# x86, ARM and RISC-V.
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")
_ANC_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)


class TcpClientLink(_RetryingStreamLink):
    def __init__(
        self, url: str, family: int, addr: tuple, source_system: int, source_component: int
    ) -> None:
        super().__init__(url, source_system, source_component)
        self._family = family
        self._addr = addr
        self._sock: socket.socket | None = None  # connecting or connected
        self._connect_deadline: float | None = None
        self._want_stamps = True
        self._start_connect()  # get the SYN out now; completion is seen by poll()

    def _start_connect(self) -> None:
        s = socket.socket(self._family, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small frames at high rate
        self._sock = s
        self._stamps = False
        self._stamp(self._want_stamps)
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
        _fds_changed()
        self._connected_now()
        return True

    def _stamp(self, on: bool) -> None:
        s = self._sock
        if s is None or not sys.platform.startswith("linux"):
            return
        try:
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, int(on))
            self._stamps = on
        except OSError:
            self._stamps = False
        _fds_changed()

    def set_arrival_stamps(self, on: bool) -> None:
        self._want_stamps = on
        self._stamp(on)

    @property
    def arrival_stamps(self) -> bool:
        return self._stamps and self._st is not None

    def _read(self, st: _Stream, n: int) -> Any:
        if not self._stamps:
            return self._rxview[: st.obj.recv_into(self._rxview, n)]
        got, anc, _flags, _addr = st.obj.recvmsg_into((self._rxview[:n],), _ANC_BYTES)
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
                sec, ns = _TIMESPEC.unpack_from(data)
                # the kernel's wall-clock time, moved onto the monotonic clock
                self.rx_stamp_s = sec + ns * 1e-9 + (time.monotonic() - time.time())
        return self._rxview[:got]

    def _close_transport(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._st = None
        _fds_changed()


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
        _fds_changed()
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
        _fds_changed()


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

    def pending_output(self) -> bool:
        for st in self._clients.values():
            if st.pending:
                return True
        return False

    def _poll(self, now_s: float, max_bytes: int, out: list[MAVLinkMessage]) -> None:
        lfd = self._listener.fileno()
        if self._ep is not None:
            ready = self._ep.poll(0)  # (fd, events) pairs, walked as they come
        else:
            ready = [(lfd, 0), *[(fd, 0) for fd in self._clients]]
        budget = max_bytes
        for fd, _events in ready:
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
