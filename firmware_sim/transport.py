"""The simulator's links: vfo_rt.io.links (the service's own transports), opened from vfo-sim's
options, and `MavIO`, which sends each message on every link and reports new peers.

`--tcp` is a `tcpin:` server (several clients, each gets every message), `--udp` an `udpin:`
bind (replies go to every sender heard from lately), `--udpout` an `udpout:` link and `--serial`
a serial link (reopened when the device comes back). None of them blocks; output a peer does
not take is dropped whole frames at a time, as a radio link would.
"""

from __future__ import annotations

import select
import time
from collections.abc import Iterable, Sequence
from typing import Any

from vfo_rt.io.links import Link, LinkObserver, open_link


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host  # links spell IPv6 hosts in brackets


def open_tcp_server(host: str, port: int, sysid: int, compid: int) -> tuple[Link, str]:
    """A tcpin link and its label (`tcp:HOST:PORT` with the port actually bound)."""
    link = open_link(f"tcpin:{_url_host(host)}:{port}", source_system=sysid,
                     source_component=compid)
    h, p = link.local_address[:2]
    return link, f"tcp:{h}:{p}"


def open_udp(host: str, port: int, sysid: int, compid: int,
             listen: bool = True) -> tuple[Link, str]:
    """An udpin (listen) or udpout link and its label (`udp:HOST:PORT` / `udpout:HOST:PORT`)."""
    link = open_link(f"{'udpin' if listen else 'udpout'}:{_url_host(host)}:{port}",
                     source_system=sysid, source_component=compid)
    if not listen:
        return link, f"udpout:{host}:{port}"
    h, p = link.local_address[:2]
    return link, f"udp:{h}:{p}"


def open_serial(device: str, baud: int, sysid: int, compid: int) -> tuple[Link, str]:
    """A serial link and its label. A device that cannot be opened at start is an error
    (OSError); one that goes away later is reopened by the link when it comes back."""
    link = open_link(f"serial:{device}:{baud}", source_system=sysid, source_component=compid,
                     baud=baud)
    if not link.connected:
        why = link.last_error
        link.close()
        raise OSError(f"cannot open {device}: {why}")
    return link, f"serial:{device}"


class _Joins(LinkObserver):
    """Collects (link, peer) for peers that joined since MavIO last looked."""

    def __init__(self) -> None:
        self.joined: list[tuple[Link, Any]] = []

    def peer_joined(self, link: Link, peer: Any) -> None:
        self.joined.append((link, peer))


class MavIO:
    """MAVLink over a set of links: every message goes to every link (or to one peer)."""

    def __init__(self, links: Iterable[Link]) -> None:
        self.links = list(links)
        self._joins = _Joins()
        for link in self.links:
            link.add_observer(self._joins)

    def send(self, msgs: Sequence[Any], to: tuple[Link, Any] | None = None) -> None:
        """msgs, in order, as one write per link (one step's sample and pose messages make one
        TCP segment, so the reader wakes once for them)."""
        if not msgs:
            return
        if to is None:
            for link in self.links:
                link.send_many(msgs)
        else:
            to[0].send_many(msgs, to=to[1])

    def pending_output(self) -> bool:
        """Some link holds a frame's tail that poll() must push out."""
        for link in self.links:  # a loop, not any(genexpr): this runs every lockstep step
            if link.pending_output():
                return True
        return False

    def wait(self, timeout_s: float) -> None:
        """Block until input may be there or the timeout passes."""
        fds = []
        for link in self.links:
            fd = link.fileno()
            if fd is not None:
                fds.append(fd)
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            pass

    def poll(self) -> tuple[list[Any], list[tuple[Link, Any]]]:
        """(decoded messages, peers that joined); also pushes out pending output."""
        now = time.monotonic()
        msgs: list[Any] = []
        for link in self.links:
            msgs += link.poll(now)
        joined, self._joins.joined = self._joins.joined, []
        return msgs, joined

    def close(self) -> None:
        for link in self.links:
            link.close()
