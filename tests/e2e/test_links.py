"""Links over real sockets on 127.0.0.1 and a pty pair; every loop is bounded, everything closed."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vfo_rt.io.links import RECONNECT_S, Link, LinkObserver, SerialLink, open_link

GCS = {"source_system": 255, "source_component": 190}
VFO = {"source_system": 1, "source_component": 191}
GARBAGE = bytes(range(0x20, 0x7F)) * 2  # no 0xFD/0xFE: a magic byte would start a bogus frame


def heartbeat(mav: mavlink.MAVLink, custom_mode: int = 0) -> mavlink.MAVLink_message:
    return mav.heartbeat_encode(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, custom_mode, 4
    )


def frame(custom_mode: int, sysid: int = 42) -> bytes:
    enc = mavlink.MAVLink(None, sysid, 1)
    return heartbeat(enc, custom_mode).pack(enc)


@pytest.fixture
def opened() -> Iterator[Callable[..., Link]]:
    """open_link() that closes every link at the end of the test, pass or fail."""
    links: list[Link] = []

    def _open(url: str, ids: dict[str, int] = VFO, **kw: int) -> Link:
        link = open_link(url, **ids, **kw)
        links.append(link)
        return link

    try:
        yield _open
    finally:
        for link in links:
            link.close()


def pump(links: list[Link], until: Callable[[], bool], timeout_s: float = 2.0) -> dict[int, list]:
    """Poll all links until `until()` holds (bounded); returns the messages per link index."""
    got: dict[int, list] = {i: [] for i in range(len(links))}
    end = time.monotonic() + timeout_s
    while True:
        now = time.monotonic()
        for i, link in enumerate(links):
            got[i] += link.poll(now)
        if until() or now > end:
            return got
        time.sleep(0.002)


def modes(msgs: list) -> list[int]:
    return [m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT"]


def collect(link: Link, n: int, timeout_s: float = 2.0) -> list:
    msgs: list = []
    end = time.monotonic() + timeout_s
    while len(msgs) < n and time.monotonic() < end:
        msgs += link.poll(time.monotonic())
        time.sleep(0.001)
    return msgs


# --- UDP --------------------------------------------------------------------------------------------
def test_udp_round_trip_and_several_udpin_peers(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    port = server.local_address[1]
    assert not server.connected and not server.send(heartbeat(server.mav))  # nobody to reply to
    gcs = [opened(f"udpout:127.0.0.1:{port}", GCS) for _ in range(3)]
    assert all(g.connected for g in gcs)

    for i, g in enumerate(gcs):
        assert g.send(heartbeat(g.mav, custom_mode=i))
    got = collect(server, 3)
    assert sorted(modes(got)) == [0, 1, 2]
    assert {m._link_peer[1] for m in got} == {g.local_address[1] for g in gcs}
    assert all(m.get_srcSystem() == 255 for m in got)
    assert server.connected and len(server.peers) == 3

    seq0 = server.mav.seq
    assert server.send(heartbeat(server.mav, custom_mode=77))
    assert server.mav.seq == (seq0 + 1) % 256
    for g in gcs:
        assert modes(collect(g, 1)) == [77]
        assert g.stats.rx_msgs == 1 and g.stats.tx_msgs == 1
    assert server.stats.rx_msgs == 3 and server.stats.tx_msgs == 1


def test_udpin_forgets_silent_peers(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    g = opened(f"udpout:127.0.0.1:{server.local_address[1]}", GCS)
    g.send(heartbeat(g.mav))
    assert collect(server, 1)
    t = time.monotonic()
    server.poll(t + 11.0)  # the poll clock says 11 s passed with no word from the peer
    assert not server.connected and server.peers == []
    assert not server.send(heartbeat(server.mav))


def test_udp_poll_told_not_readable_skips_the_read_until_the_sweep_is_due(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    g = opened(f"udpout:127.0.0.1:{server.local_address[1]}", GCS)
    g.send(heartbeat(g.mav, custom_mode=1))
    assert modes(collect(server, 1)) == [1]  # a peer, and the first sweep set for 1 s on
    g.send(heartbeat(g.mav, custom_mode=2))
    time.sleep(0.05)  # the datagram is in the socket
    t = time.monotonic()
    assert server.poll(t, readable=False) == []  # told "nothing readable": no read
    assert modes(server.poll(t)) == [2]  # still there, read as usual
    g.send(heartbeat(g.mav, custom_mode=3))
    time.sleep(0.05)
    # the peer sweep is due: the link polls (and reads) whatever it was told
    assert modes(server.poll(t + 2.0, readable=False)) == [3]


def test_on_connect_and_mav_send_helpers(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    calls: list[str] = []
    server.on_connect = lambda: calls.append("in")
    g = opened(f"udpout:127.0.0.1:{server.local_address[1]}", GCS)
    g.on_connect = lambda: calls.append("out")
    g.poll(time.monotonic())  # udpout is up from the start: announced at its first poll
    g.poll(time.monotonic())
    g.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 5, 4)
    assert modes(collect(server, 1)) == [5]
    assert calls == ["out", "in"]
    assert g.stats.tx_msgs == 1 and g.mav.seq == 1


def test_udp_garbage_and_truncated_datagrams_are_skipped_and_counted(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    g = opened(f"udpout:127.0.0.1:{server.local_address[1]}", GCS)
    bad_crc = bytearray(frame(9))
    bad_crc[-1] ^= 0xFF
    g.send_bytes(GARBAGE + frame(1) + GARBAGE + bytes(bad_crc) + frame(2))
    g.send_bytes(frame(3)[:-4])  # truncated: must not swallow the next datagram
    g.send_bytes(frame(4))
    got = collect(server, 3)
    assert modes(got) == [1, 2, 4]
    assert server.stats.rx_bad == 4  # two garbage runs, one CRC error, one truncated datagram


def test_poll_is_bounded_by_max_bytes(opened) -> None:
    server = opened("udpin:127.0.0.1:0")
    g = opened(f"udpout:127.0.0.1:{server.local_address[1]}", GCS)
    for i in range(10):
        g.send_bytes(frame(i))
    n = len(frame(0))
    time.sleep(0.02)
    first = server.poll(time.monotonic(), max_bytes=3 * n)
    assert len(first) == 3
    rest = collect(server, 7)
    assert modes(first + rest) == list(range(10))


def test_ipv6_udp_round_trip(opened) -> None:
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback")
    server = opened("udpin:[::1]:0")
    g = opened(f"udpout:[::1]:{server.local_address[1]}", GCS)
    g.send(heartbeat(g.mav, 6))
    assert modes(collect(server, 1)) == [6]


# --- TCP --------------------------------------------------------------------------------------------
def test_tcp_round_trip_with_two_clients(opened) -> None:
    server = opened("tcpin:127.0.0.1:0")
    port = server.local_address[1]
    clients = [opened(f"tcp:127.0.0.1:{port}", GCS) for _ in range(2)]
    ups: list[int] = []
    clients[0].on_connect = lambda: ups.append(0)
    pump([server, *clients], lambda: len(server.peers) == 2 and all(c.connected for c in clients))
    assert server.connected and all(c.connected and c.fileno() is not None for c in clients)
    assert ups == [0]

    for i, c in enumerate(clients):
        assert c.send(heartbeat(c.mav, i))
    got = collect(server, 2)
    assert sorted(modes(got)) == [0, 1]
    assert len({m._link_peer for m in got}) == 2

    assert server.send(heartbeat(server.mav, 50))  # goes to every client
    for c in clients:
        assert modes(collect(c, 1)) == [50]


def test_tcp_stream_garbage_between_frames(opened) -> None:
    server = opened("tcpin:127.0.0.1:0")
    c = opened(f"tcp:127.0.0.1:{server.local_address[1]}", GCS)
    pump([server, c], lambda: c.connected and server.connected)
    data = GARBAGE + frame(1) + GARBAGE + frame(2) + frame(3)
    for i in range(0, len(data), 7):  # dribbled in small pieces: frames split across reads
        assert c.send_bytes(data[i : i + 7])
    got = collect(server, 3)
    assert modes(got) == [1, 2, 3]
    assert server.stats.rx_bad >= 2  # a garbage run split across reads counts once per piece


def test_tcp_client_reconnects_after_server_restart(opened) -> None:
    server = opened("tcpin:127.0.0.1:0")
    port = server.local_address[1]
    c = opened(f"tcp:127.0.0.1:{port}", GCS)
    ups: list[float] = []
    c.on_connect = lambda: ups.append(time.monotonic())
    pump([server, c], lambda: c.connected and server.connected)
    assert len(ups) == 1

    server.close()
    pump([c], lambda: not c.connected)
    assert not c.connected and c.fileno() is None
    assert not c.send(heartbeat(c.mav))  # down: dropped, counted, no exception

    server = opened(f"tcpin:127.0.0.1:{port}")  # the "simulator" comes back on the same port
    pump([server, c], lambda: c.connected and server.connected, timeout_s=3 * RECONNECT_S + 2)
    assert c.connected and c.stats.reconnects == 1 and len(ups) == 2
    assert c.send(heartbeat(c.mav, 8))
    assert modes(collect(server, 1)) == [8]
    assert c.stats.tx_dropped == 1


def test_send_on_down_links_never_raises_or_blocks(opened) -> None:
    with socket.socket() as s:  # a port with (almost certainly) no listener
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    c = opened(f"tcp:127.0.0.1:{port}", GCS)
    t0 = time.monotonic()
    for i in range(200):
        assert c.poll(t0 + i * 0.01) == []  # fake clock: several backoff periods
        assert c.send(heartbeat(c.mav)) is False
    assert time.monotonic() - t0 < 2.0  # loose: would take minutes if anything blocked
    assert not c.connected and c.stats.tx_dropped == 200 and c.stats.io_errors >= 1

    c.close()
    assert c.send_bytes(b"x") is False and c.poll(time.monotonic()) == []


# --- serial over a pty pair -------------------------------------------------------------------------
@pytest.fixture
def pty_pair() -> Iterator[Callable[[], tuple[int, str]]]:
    fds: list[int] = []

    def _new() -> tuple[int, str]:
        master, slave = os.openpty()
        fds.extend([master, slave])
        return master, os.ttyname(slave)

    try:
        yield _new
    finally:
        for fd in fds:
            try:
                os.close(fd)
            except OSError:
                pass  # closed by the test on purpose


def read_master(master: int, n: int, timeout_s: float = 2.0) -> list:
    parser = mavlink.MAVLink(None)
    msgs: list = []
    end = time.monotonic() + timeout_s
    os.set_blocking(master, False)
    while len(msgs) < n and time.monotonic() < end:
        try:
            msgs += parser.parse_buffer(os.read(master, 4096)) or []
        except BlockingIOError:
            time.sleep(0.001)
    return msgs


def test_serial_over_pty_both_directions(opened, pty_pair) -> None:
    master, path = pty_pair()
    link = opened(f"serial:{path}:57600")
    assert isinstance(link, SerialLink) and link.connected and link.baud == 57600
    os.write(master, GARBAGE + frame(3) + frame(4))
    assert modes(collect(link, 2)) == [3, 4]
    assert link.stats.rx_bad == 1
    assert link.send(heartbeat(link.mav, 12))
    back = read_master(master, 1)
    assert modes(back) == [12] and back[0].get_srcSystem() == VFO["source_system"]


def test_serial_reopens_when_device_comes_back(opened, pty_pair, tmp_path) -> None:
    master, path = pty_pair()
    alias = tmp_path / "ttyVEHICLE"  # a stable name, as udev gives a USB adapter
    alias.symlink_to(path)
    link = opened(f"serial:{alias}")
    ups: list[int] = []
    link.on_connect = lambda: ups.append(1)
    t = time.monotonic()
    link.poll(t)
    assert link.connected and ups == [1]

    os.close(master)  # unplugged
    pump([link], lambda: not link.connected)
    assert not link.connected and link.fileno() is None and not link.send_bytes(frame(0))

    master2, path2 = pty_pair()
    alias.unlink()
    alias.symlink_to(path2)
    t = time.monotonic()
    link.poll(t)  # within the backoff: no reopen attempt yet
    link.poll(t + RECONNECT_S + 0.1)
    assert link.connected and link.stats.reconnects == 1 and ups == [1, 1]
    os.write(master2, frame(21))
    assert modes(collect(link, 1)) == [21]


# --- URLs -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "url",
    [
        "",
        "localhost:5760",
        "ftp:127.0.0.1:21",
        "tcp:127.0.0.1",
        "tcp:127.0.0.1:port",
        "tcp:127.0.0.1:70000",
        "udpout:127.0.0.1:0",
        "tcp::5760",
        "tcp:::1:5760",
        "tcp:[::1:5760",
        "serial:",
    ],
)
def test_bad_urls_raise_value_error(url: str) -> None:
    with pytest.raises(ValueError, match="accepted forms"):
        open_link(url, **VFO)


def test_serial_url_forms(opened) -> None:
    by_path = "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0"  # colons in the name
    cases = {
        "/dev/ttyNOPE0": ("/dev/ttyNOPE0", 115200),
        "/dev/ttyNOPE0,57600": ("/dev/ttyNOPE0", 57600),
        "serial:/dev/ttyNOPE0:921600": ("/dev/ttyNOPE0", 921600),
        f"serial:{by_path}": (by_path, 115200),
        f"serial:{by_path}:57600": (by_path, 57600),
    }
    for url, (dev, baud) in cases.items():
        link = opened(url)
        assert isinstance(link, SerialLink) and (link.device, link.baud) == (dev, baud)
        assert not link.connected and link.poll(time.monotonic()) == []  # absent: retried, no raise


def test_tcp_full_buffer_drops_whole_frames_only(opened) -> None:
    server = opened("tcpin:127.0.0.1:0")
    c = opened(f"tcp:127.0.0.1:{server.local_address[1]}", GCS)
    pump([server, c], lambda: c.connected and server.connected)
    (st,) = server._clients.values()
    st.obj.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # fill up quickly
    enc = server.mav
    big = enc.file_transfer_protocol_encode(0, 0, 0, bytes(range(251)))  # ~270-byte frames
    sent = 0
    for _ in range(50_000):  # the client reads nothing meanwhile
        if not server.send(big):
            break
        sent += 1
    assert server.stats.tx_dropped == 1 and server.stats.tx_msgs == sent
    got = collect(c, sent, timeout_s=3.0)
    for _ in range(50):  # the pending tail of a partly written frame goes out on poll()
        server.poll(time.monotonic())
        got += c.poll(time.monotonic())
    assert len(got) == sent and c.stats.rx_bad == 0  # stream never lost sync
    assert [m.get_seq() for m in got[:3]] == [0, 1, 2]


def test_partial_write_keeps_the_tail_and_drops_whole_frames() -> None:
    from vfo_rt.io.links import _Stream

    wire = bytearray()
    room = [5]  # bytes the "OS buffer" takes before it is full

    def write(data) -> int:
        if room[0] == 0:
            raise BlockingIOError
        n = min(room[0], len(data))
        wire.extend(bytes(data[:n]))
        room[0] -= n
        return n

    st = _Stream(write, mavlink.MAVLink(None), None, None)
    f1, f2, f3 = frame(1), frame(2), frame(3)
    assert st.put(f1) and len(st.pending) == len(f1) - 5  # partly written: tail kept
    assert not st.put(f2)  # tail cannot go yet: f2 dropped whole, never interleaved
    room[0] = 1000
    assert st.put(f3) and not st.pending
    assert modes(mavlink.MAVLink(None).parse_buffer(bytes(wire))) == [1, 3]


# --- observers and per-peer sends (the simulator's needs) ------------------------------------------
class Recorder(LinkObserver):
    def __init__(self) -> None:
        self.events: list[tuple[str, Any]] = []

    def frame_received(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        self.events.append(("in", bytes(frame)))

    def frame_sent(self, link: Link, frame: bytes | bytearray, t_unix_s: float) -> None:
        self.events.append(("out", bytes(frame)))

    def link_closed(self, link: Link) -> None:
        self.events.append(("closed", None))

    def peer_joined(self, link: Link, peer: Any) -> None:
        self.events.append(("joined", peer))


@pytest.mark.parametrize("scheme", ["tcp", "udp"])
def test_peer_joined_and_send_to_one_peer(opened, scheme: str) -> None:
    server = opened(f"{scheme}in:127.0.0.1:0")
    rec = Recorder()
    server.add_observer(rec)
    port = server.local_address[1]
    client_url = f"{'tcp' if scheme == 'tcp' else 'udpout'}:127.0.0.1:{port}"
    clients = [opened(client_url, GCS) for _ in range(2)]
    if scheme == "udp":  # a udpin peer exists once it has been heard from
        for c in clients:
            assert c.send(heartbeat(c.mav, 7))
    pump([server, *clients], lambda: len(server.peers) == 2)
    joined = [p for kind, p in rec.events if kind == "joined"]
    assert len(joined) == 2 and sorted(joined) == sorted(server.peers)
    received = [f for kind, f in rec.events if kind == "in"]
    assert len(received) == (2 if scheme == "udp" else 0)
    assert all(f[0] == 0xFD for f in received)

    assert server.send(heartbeat(server.mav, 60), to=joined[0])  # that peer alone
    assert server.send(heartbeat(server.mav, 61))  # every peer
    got = [modes(collect(c, 2, timeout_s=0.5)) for c in clients]
    assert sorted(got) == [[60, 61], [61]]
    if scheme == "udp":  # and it was the right one
        ports = [c.local_address[1] for c in clients]
        assert got[ports.index(joined[0][1])] == [60, 61]
    sent = [f for kind, f in rec.events if kind == "out"]
    assert len(sent) == 2 and all(f[0] == 0xFD for f in sent)
    assert not server.send(heartbeat(server.mav, 62), to=("127.0.0.1", 9))  # not a peer
    server.close()
    server.close()
    assert [k for k, _ in rec.events].count("closed") == 1  # told once


def test_tcp_client_told_not_readable_skips_the_read_but_not_an_unsent_tail(opened) -> None:
    server = opened("tcpin:127.0.0.1:0")
    c = opened(f"tcp:127.0.0.1:{server.local_address[1]}", GCS)
    pump([server, c], lambda: server.connected and c.connected)
    assert server.send(heartbeat(server.mav, 7))
    time.sleep(0.05)  # the frame is in the client's socket
    t = time.monotonic()
    assert c.poll(t, readable=False) == []  # told "nothing readable": no read
    assert modes(c.poll(t)) == [7]  # still there, read as usual
    # an unsent tail is due whatever select() said: poll pushes it out (and reads)
    c._st.pending += frame(8)  # as _Stream.put leaves a partly written frame
    assert server.send(heartbeat(server.mav, 9))
    time.sleep(0.05)
    assert modes(c.poll(t, readable=False)) == [9] and not c._st.pending
    assert modes(collect(server, 1)) == [8]


@pytest.mark.parametrize("scheme", ["tcp", "udp"])
def test_send_many_writes_the_frames_at_once_and_tells_each(opened, scheme: str) -> None:
    """One step's messages in one write: a UDP peer gets one datagram holding them all, a TCP
    peer the same bytes; observers and counters still see each frame."""
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if scheme == "udp" else socket.SOCK_STREAM)
    raw.settimeout(2.0)
    try:
        raw.bind(("127.0.0.1", 0))
        port = raw.getsockname()[1]
        if scheme == "tcp":
            raw.listen(1)
            link = opened(f"tcp:127.0.0.1:{port}")
            pump([link], lambda: link.connected)
            peer, _ = raw.accept()
            peer.settimeout(2.0)
        else:
            link = opened(f"udpout:127.0.0.1:{port}")
            peer = raw
        rec = Recorder()
        link.add_observer(rec)
        msgs = [heartbeat(link.mav, k) for k in (1, 2, 3)]
        assert link.send_many(msgs)
        data = peer.recv(65536)
        if scheme == "tcp":  # a stream: read on until the three frames are in
            while len(mavlink.MAVLink(None).parse_buffer(data) or []) < 3:
                data += peer.recv(65536)
        assert modes(mavlink.MAVLink(None).parse_buffer(data) or []) == [1, 2, 3]
        sent = [f for kind, f in rec.events if kind == "out"]
        assert b"".join(sent) == data and len(sent) == 3
        assert link.stats.tx_msgs == 3 and link.stats.tx_bytes == len(data)
        assert [m.get_seq() for m in msgs] == [0, 1, 2]
        if scheme == "tcp":
            peer.close()
    finally:
        raw.close()
