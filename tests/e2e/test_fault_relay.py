"""The fault relays (tools/fault_relay/) with plain loopback sockets."""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from collections.abc import Iterator

import pytest

from tools.fault_relay import FaultSpec, TcpRelay, UdpRelay

LO = "127.0.0.1"


def _udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LO, 0))
    return s


@pytest.fixture
def udp_pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    """(client, target) sockets, both bound on loopback."""
    client, target = _udp_socket(), _udp_socket()
    try:
        yield client, target
    finally:
        client.close()
        target.close()


def _recv_all(sock: socket.socket, quiet_s: float = 0.3, limit: int = 100_000) -> list[bytes]:
    """Datagrams until none arrives for quiet_s."""
    out: list[bytes] = []
    while len(out) < limit:
        r, _, _ = select.select([sock], [], [], quiet_s)
        if not r:
            break
        out.append(sock.recv(65536))
    return out


def _send_numbered(
    client: socket.socket, target: socket.socket, relay: UdpRelay, n: int, gap_s: float = 0.0
) -> list[int]:
    """Send n numbered datagrams through the relay in small bursts (so no kernel buffer
    overflows on the way) and return the numbers the target got, in arrival order."""
    got: list[int] = []
    for i in range(n):
        client.sendto(struct.pack("!I", i), (LO, relay.port))
        if gap_s:
            time.sleep(gap_s)
        if i % 100 == 99:
            got += [struct.unpack("!I", d)[0] for d in _recv_all(target, quiet_s=0.02)]
    got += [struct.unpack("!I", d)[0] for d in _recv_all(target, quiet_s=0.15)]
    return got


def _eventually(cond, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def test_faultspec_validates():
    with pytest.raises(ValueError):
        FaultSpec(drop=1.5)
    with pytest.raises(ValueError):
        FaultSpec(delay_s=-0.1)
    with pytest.raises(ValueError):
        FaultSpec(jitter_s=float("nan"))


def test_udp_passes_both_ways_and_replies_to_last_client(udp_pair):
    client, target = udp_pair
    with UdpRelay(0, target.getsockname(), seed=1) as relay:
        client.sendto(b"ping", (LO, relay.port))
        data, addr = target.recvfrom(100)
        assert data == b"ping" and addr[1] == relay.upstream_port
        target.sendto(b"pong", addr)
        client.settimeout(2)
        assert client.recvfrom(100) == (b"pong", (LO, relay.port))
        # A second client takes over the replies.
        other = _udp_socket()
        try:
            other.sendto(b"hi", (LO, relay.port))
            assert target.recvfrom(100)[0] == b"hi"
            target.sendto(b"for-other", addr)
            other.settimeout(2)
            assert other.recv(100) == b"for-other"
        finally:
            other.close()
        # the counters move just after the send, in the relay thread
        assert _eventually(lambda: relay.to_client.forwarded == 2)
        assert relay.to_target.forwarded == 2


def test_udp_drop_rate_near_setting_and_repeatable(udp_pair):
    client, target = udp_pair
    n = 2000
    runs = []
    for _ in range(2):
        with UdpRelay(0, target.getsockname(), seed=42, drop=0.2) as relay:
            got = _send_numbered(client, target, relay, n)
            c = relay.to_target
            assert c.received == n
            assert c.dropped + c.forwarded == n
            assert len(got) == c.forwarded
        runs.append(got)
    assert 0.17 <= 1 - len(runs[0]) / n <= 0.23  # 2000 draws: sd of the rate is 0.9 %
    assert runs[0] == runs[1]  # same seed, same traffic: the same datagrams lost


def test_udp_different_seeds_lose_different_datagrams(udp_pair):
    client, target = udp_pair
    sets = []
    for seed in (1, 2):
        with UdpRelay(0, target.getsockname(), seed=seed, drop=0.3) as relay:
            sets.append(set(_send_numbered(client, target, relay, 300)))
    assert sets[0] != sets[1]


def test_udp_per_direction_faults(udp_pair):
    client, target = udp_pair
    relay = UdpRelay(
        0, target.getsockname(), seed=3, to_target=FaultSpec(), to_client=FaultSpec(drop=1.0)
    )
    with relay:
        for _ in range(20):
            client.sendto(b"q", (LO, relay.port))
        for data in _recv_all(target, quiet_s=0.2):
            target.sendto(data, (LO, relay.upstream_port))
        assert _recv_all(client, quiet_s=0.2) == []
        assert relay.to_target.forwarded == 20 and relay.to_client.dropped == 20


def test_udp_duplicates(udp_pair):
    client, target = udp_pair
    n = 1000
    with UdpRelay(0, target.getsockname(), seed=7, dup=0.3) as relay:
        got = _send_numbered(client, target, relay, n)
        c = relay.to_target
        assert len(got) == n + c.duplicated
    assert set(got) == set(range(n))
    assert 0.25 <= c.duplicated / n <= 0.35


def test_udp_reorder_swaps_neighbours_without_loss(udp_pair):
    client, target = udp_pair
    n = 400
    with UdpRelay(0, target.getsockname(), seed=11, reorder=0.2) as relay:
        # 2 ms apart: the next datagram always comes within the hold-back window.
        got = _send_numbered(client, target, relay, n, gap_s=0.002)
        reordered = relay.to_target.reordered
    assert sorted(got) == list(range(n))
    inversions = sum(1 for a, b in zip(got, got[1:]) if a > b)
    assert inversions == reordered
    assert 0.1 * n <= reordered <= 0.3 * n


def test_udp_reorder_releases_a_lone_datagram(udp_pair):
    client, target = udp_pair
    with UdpRelay(0, target.getsockname(), seed=0, reorder=1.0) as relay:
        client.sendto(b"alone", (LO, relay.port))
        target.settimeout(1.0)
        assert target.recv(100) == b"alone"  # held, nobody overtook it, sent anyway
        assert relay.to_target.reordered == 0


def _one_way_delays(client, target, relay, n: int) -> list[float]:
    out = []
    target.settimeout(2.0)
    for _ in range(n):
        t0 = time.monotonic()
        client.sendto(b"d", (LO, relay.port))
        target.recv(100)
        out.append(time.monotonic() - t0)
    return out


def test_udp_delay_and_jitter(udp_pair):
    client, target = udp_pair
    with UdpRelay(0, target.getsockname(), seed=5, delay_s=0.08) as relay:
        d = _one_way_delays(client, target, relay, 5)
    assert all(0.08 <= x < 0.16 for x in d), d
    with UdpRelay(0, target.getsockname(), seed=5, delay_s=0.05, jitter_s=0.04) as relay:
        d = _one_way_delays(client, target, relay, 20)
    assert all(0.01 <= x < 0.12 for x in d), d
    assert max(d) - min(d) > 0.02  # it does vary


def test_udp_relay_lifetime_is_bounded(udp_pair):
    _client, target = udp_pair
    relay = UdpRelay(0, target.getsockname(), seed=0, lifetime_s=0.2).start()
    try:
        assert relay.join(2.0)
        assert not relay.alive
    finally:
        relay.stop()
    relay.stop()  # idempotent


# ---- TCP ------------------------------------------------------------------------------------
class EchoServer:
    """A TCP echo server on loopback, one thread, bounded lifetime, counts connections."""

    def __init__(self, lifetime_s: float = 30.0) -> None:
        self.sock = socket.create_server((LO, 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.accepted = 0
        self.closed = 0
        self._stop = threading.Event()
        self._end = time.monotonic() + lifetime_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        clients: list[socket.socket] = []
        try:
            while not self._stop.is_set() and time.monotonic() < self._end:
                r, _, _ = select.select([self.sock, *clients], [], [], 0.02)
                for s in r:
                    if s is self.sock:
                        c, _ = self.sock.accept()
                        clients.append(c)
                        self.accepted += 1
                        continue
                    try:
                        data = s.recv(65536)
                    except OSError:
                        data = b""
                    if data:
                        s.sendall(data)
                    else:
                        clients.remove(s)
                        s.close()
                        self.closed += 1
        finally:
            for c in clients:
                c.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


@pytest.fixture
def echo() -> Iterator[EchoServer]:
    srv = EchoServer()
    try:
        yield srv
    finally:
        srv.close()


def _connect(port: int) -> socket.socket:
    s = socket.create_connection((LO, port), timeout=2.0)
    s.settimeout(2.0)
    return s


def _echo_roundtrip(s: socket.socket, payload: bytes) -> bytes:
    s.sendall(payload)
    got = b""
    while len(got) < len(payload):
        chunk = s.recv(65536)
        if not chunk:
            break
        got += chunk
    return got


def _closed_by_peer(s: socket.socket, timeout_s: float = 2.0) -> bool:
    s.settimeout(timeout_s)
    try:
        return s.recv(100) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def test_tcp_relays_bytes_both_ways(echo):
    with TcpRelay(0, (LO, echo.port), seed=0) as relay:
        s = _connect(relay.port)
        try:
            big = bytes(range(256)) * 4000  # > one chunk, keeps its order
            assert _echo_roundtrip(s, big) == big
        finally:
            s.close()
        assert relay.counters.bytes_to_target == len(big)
        assert relay.counters.bytes_to_client == len(big)


def test_tcp_delay(echo):
    with TcpRelay(0, (LO, echo.port), seed=0, delay_s=0.1) as relay:
        s = _connect(relay.port)
        try:
            t0 = time.monotonic()
            assert _echo_roundtrip(s, b"abc") == b"abc"
            rtt = time.monotonic() - t0
        finally:
            s.close()
    assert 0.2 <= rtt < 0.4


def test_tcp_cut_closes_refuses_then_accepts_again(echo):
    with TcpRelay(0, (LO, echo.port), seed=0) as relay:
        s = _connect(relay.port)
        assert relay.wait_connections(1)
        assert _echo_roundtrip(s, b"before") == b"before"
        t0 = time.monotonic()
        relay.cut(0.6)
        assert relay.cut_active
        assert _closed_by_peer(s)
        s.close()
        # During the cut a new connection is taken and closed at once, never relayed.
        s2 = _connect(relay.port)
        assert _closed_by_peer(s2)
        s2.close()
        assert relay.counters.refused >= 1
        accepted_before = echo.accepted
        # After the cut: relayed again (a client retrying every 0.1 s gets through).
        deadline = t0 + 3.0
        ok = False
        while time.monotonic() < deadline and not ok:
            s3 = _connect(relay.port)
            try:
                s3.sendall(b"after")
                s3.settimeout(0.5)
                try:
                    ok = s3.recv(100) == b"after"
                except (TimeoutError, ConnectionResetError):
                    ok = False
            finally:
                s3.close()
            if not ok:
                time.sleep(0.1)
        assert ok
        assert time.monotonic() - t0 >= 0.6
        assert echo.accepted == accepted_before + 1
        c = relay.counters
        assert c.cuts == 1 and c.accepted == 2 and c.closed >= 1


def test_tcp_target_down_closes_client():
    port = socket.socket()
    port.bind((LO, 0))
    dead = port.getsockname()[1]
    port.close()  # nothing listens there now
    with TcpRelay(0, (LO, dead), seed=0) as relay:
        s = _connect(relay.port)
        try:
            assert _closed_by_peer(s)
        finally:
            s.close()
        assert relay.counters.connect_failures == 1


def test_tcp_cut_needs_a_running_relay(echo):
    relay = TcpRelay(0, (LO, echo.port), seed=0)
    try:
        with pytest.raises(RuntimeError):
            relay.cut(1.0)
    finally:
        relay.stop()
