"""Byte transports (TCP server, UDP, serial) behind one small interface, and the MAVLink framing.

A transport only moves bytes: `poll()` reads whatever is there without blocking, `write()`
queues bytes for every peer (or one) and never blocks; output to a peer that does not read is
queued up to a cap and then dropped, as a radio link would. `MavIO` owns one MAVLink encoder
and one parser per peer (a byte stream per peer, so frames never interleave).
"""

from __future__ import annotations

import errno
import itertools
import os
import select
import socket
import sys
from collections.abc import Hashable, Iterable

from pymavlink.dialects.v20 import ardupilotmega as mav

_READ_SIZE = 65536
_BACKLOG_CAP = 1 << 20  # bytes queued per peer before new output is dropped
_MAX_TCP_CLIENTS = 8


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class Transport:
    """Base: a set of peers, each with its own output queue."""

    label = "?"

    def __init__(self) -> None:
        self.new_peers: list[Hashable] = []  # joined since last looked at (MavIO drains it)
        self.gone_peers: list[Hashable] = []
        self._out: dict[Hashable, bytearray] = {}

    def fileno(self) -> list[int]:
        raise NotImplementedError

    def poll(self) -> list[tuple[Hashable, bytes]]:
        raise NotImplementedError

    def _send(self, peer: Hashable, data: bytes) -> int:
        """Write what the OS takes now; return the count (0 if it would block)."""
        raise NotImplementedError

    def write(self, data: bytes, peer: Hashable | None = None) -> None:
        for key in self._out if peer is None else (peer,):
            q = self._out.get(key)
            if q is not None and len(q) + len(data) <= _BACKLOG_CAP:
                q += data
        self.flush()

    def flush(self) -> None:
        for key, q in list(self._out.items()):
            if not q:
                continue
            try:
                n = self._send(key, bytes(q))
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop(key)
                continue
            del q[:n]

    def _add(self, key: Hashable, joined: bool = True) -> None:
        self._out[key] = bytearray()
        if joined:  # a peer there from the start hears the first broadcast: no news
            self.new_peers.append(key)

    def _drop(self, key: Hashable) -> None:
        if self._out.pop(key, None) is not None:
            self.gone_peers.append(key)

    def close(self) -> None:
        raise NotImplementedError


class TcpServer(Transport):
    """Listens like ArduPilot SITL; several clients at once, each gets every message."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._srv = socket.create_server((host, port), family=family, backlog=4)
        self._srv.setblocking(False)
        self._clients: dict[int, socket.socket] = {}
        self._ids = itertools.count(1)
        h, p = self._srv.getsockname()[:2]
        self.label = f"tcp:{h}:{p}"
        self.port = p

    def fileno(self) -> list[int]:
        return [self._srv.fileno(), *(s.fileno() for s in self._clients.values())]

    def poll(self) -> list[tuple[Hashable, bytes]]:
        self._accept()
        got = []
        for key, sock in list(self._clients.items()):
            try:
                data = sock.recv(_READ_SIZE)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if data:
                got.append((key, data))
            else:
                self._drop(key)
        return got

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._srv.accept()
            except (BlockingIOError, InterruptedError):
                return
            if len(self._clients) >= _MAX_TCP_CLIENTS:
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            key = next(self._ids)
            self._clients[key] = sock
            self._add(key)

    def _send(self, peer: Hashable, data: bytes) -> int:
        return self._clients[peer].send(data)

    def _drop(self, key: Hashable) -> None:
        sock = self._clients.pop(key, None)
        if sock is not None:
            sock.close()
        super()._drop(key)

    def close(self) -> None:
        for key in list(self._clients):
            self._drop(key)
        self._srv.close()


class UdpLink(Transport):
    """UDP: listen and reply to the last sender, or (udpout) talk to a fixed peer."""

    def __init__(self, host: str, port: int, listen: bool = True) -> None:
        super().__init__()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._peer: tuple[str, int] | None = None
        if listen:
            self._sock.bind((host, port))
            h, p = self._sock.getsockname()[:2]
            self.label, self.port = f"udp:{h}:{p}", p
        else:
            self._peer = (host, port)
            self.label, self.port = f"udpout:{host}:{port}", port
            self._add("peer", joined=False)

    def fileno(self) -> list[int]:
        return [self._sock.fileno()]

    def poll(self) -> list[tuple[Hashable, bytes]]:
        got = []
        while True:
            try:
                data, addr = self._sock.recvfrom(_READ_SIZE)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return got
            except OSError:
                return got
            if "peer" not in self._out:
                self._add("peer")
            self._peer = addr
            got.append(("peer", data))

    def _send(self, peer: Hashable, data: bytes) -> int:
        try:
            self._sock.sendto(data, self._peer)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # a datagram link just loses it
        return len(data)

    def close(self) -> None:
        self._sock.close()


class SerialLink(Transport):
    """A serial device (or a pty) via pyserial; raw non-blocking reads/writes on its fd."""

    def __init__(self, device: str, baud: int) -> None:
        import serial  # only needed for this transport

        super().__init__()
        self._ser = serial.Serial(device, baud, timeout=0, write_timeout=0, exclusive=True)
        self._fd = self._ser.fileno()
        os.set_blocking(self._fd, False)
        self.label = f"serial:{device}"
        self._add("port", joined=False)

    def fileno(self) -> list[int]:
        return [self._fd] if self._ser.is_open else []

    def poll(self) -> list[tuple[Hashable, bytes]]:
        if not self._ser.is_open:
            return []
        try:
            data = os.read(self._fd, _READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            # EIO: the device went away (a pty whose other end closed). Stop using it rather
            # than spin on an fd that select keeps reporting readable.
            print(f"vfo-sim: {self.label}: {exc}; closing it", file=sys.stderr)
            self.close()
            return []
        return [("port", data)] if data else []

    def _send(self, peer: Hashable, data: bytes) -> int:
        if not self._ser.is_open:
            return len(data)
        try:
            return os.write(self._fd, data)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return 0
            raise

    def _drop(self, key: Hashable) -> None:
        pass  # a serial port never goes away by itself

    def close(self) -> None:
        self._ser.close()


class _Sink:
    """File-like target for the encoder: collects the bytes of one packed message."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, data: bytes) -> None:
        self.data += bytes(data)


class MavIO:
    """MAVLink over a set of transports: one encoder (one seq), one parser per peer."""

    def __init__(self, transports: Iterable[Transport], sysid: int, compid: int) -> None:
        self.transports = list(transports)
        self._sink = _Sink()
        self._enc = mav.MAVLink(self._sink, srcSystem=sysid, srcComponent=compid)
        self._parsers: dict[tuple[int, Hashable], mav.MAVLink] = {}

    def send(self, msgs: Iterable, to: tuple[Transport, Hashable] | None = None) -> None:
        for msg in msgs:
            self._sink.data = b""
            self._enc.send(msg)
            if to is None:
                for t in self.transports:
                    t.write(self._sink.data)
            else:
                to[0].write(self._sink.data, to[1])

    def wait(self, timeout_s: float) -> None:
        """Block until input may be there or the timeout passes."""
        fds = [fd for t in self.transports for fd in t.fileno()]
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            pass

    def poll(self) -> tuple[list, list[tuple[Transport, Hashable]]]:
        """(decoded messages, peers that joined); also pushes out queued output."""
        msgs: list = []
        joined: list[tuple[Transport, Hashable]] = []
        for t in self.transports:
            t.flush()
            for peer, data in t.poll():
                parser = self._parsers.get((id(t), peer))
                if parser is None:
                    parser = mav.MAVLink(None)
                    parser.robust_parsing = True  # line noise yields BAD_DATA, not exceptions
                    self._parsers[(id(t), peer)] = parser
                for m in parser.parse_buffer(data) or ():
                    if m.get_type() != "BAD_DATA":
                        msgs.append(m)
            joined.extend((t, p) for p in t.new_peers)
            t.new_peers.clear()
            for p in t.gone_peers:
                self._parsers.pop((id(t), p), None)
            t.gone_peers.clear()
        return msgs, joined

    def close(self) -> None:
        for t in self.transports:
            t.close()
