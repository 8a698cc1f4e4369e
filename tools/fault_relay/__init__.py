"""Fault-injecting relays on loopback, for reliability tests of the service's links.

`UdpRelay` sits between a UDP client (e.g. a ground station) and a UDP server (the service's
udpin port) and, per direction, drops, duplicates, reorders and delays datagrams. MAVLink over
UDP carries whole frames per datagram, so each fault hits whole messages. Every decision comes
from a seeded `random.Random` per direction (four draws per datagram, always in the same
order), so the same traffic with the same seed meets the same faults.

`TcpRelay` forwards a TCP byte stream both ways (optionally delayed) and can `cut()` the link:
both sides are closed and new connections are accepted and closed at once for a while, then
accepted and relayed again.

Both run one background thread with a select loop that stops by itself after `lifetime_s`;
`stop()` (or leaving the `with` block) ends it and closes every socket. Only 127.0.0.1 is used.

Layout: worker.py (the constants and the select-loop thread both relays share), udp.py
(FaultSpec, UdpRelay), tcp.py (TcpRelay); this package re-exports them.
"""

from tools.fault_relay.tcp import TcpCounters, TcpRelay
from tools.fault_relay.udp import FaultSpec, RelayCounters, UdpRelay
from tools.fault_relay.worker import DEFAULT_LIFETIME_S, LOOPBACK, Address

__all__ = [
    "DEFAULT_LIFETIME_S",
    "LOOPBACK",
    "Address",
    "FaultSpec",
    "RelayCounters",
    "TcpCounters",
    "TcpRelay",
    "UdpRelay",
]
