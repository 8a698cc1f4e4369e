"""UDP links: udpin (bind; replies go to every peer heard from lately) and udpout (send to one
address from an ephemeral port)."""


from __future__ import annotations

import logging
import socket
from typing import Any

from vfo_rt.io.link import (
    UDP_PEER_TTL_S,
    Link,
    LinkOpenError,
    MAVLinkMessage,
    _addr,
    _reset_parser,
    log,
)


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

    def _idle(self, now_s: float) -> bool:
        return not self.listen or now_s < self._next_expiry  # else the peer sweep is due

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
