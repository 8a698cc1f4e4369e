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

The contract (`Link`, observers, signing) is in `link.py`; the transports in `stream_links.py`
and `udp_link.py`. This module turns a URL into one of them and re-exports the public names.

Parsing is pymavlink's robust parser: garbage comes back as BAD_DATA, which we count and drop. Its
limit: a stray 0xFD/0xFE byte in a byte stream (TCP, serial) is taken as a frame start and the
bogus frame may swallow the valid frame that follows (UDP is safe: we resync per datagram).
"""

from __future__ import annotations

import socket

from vfo_rt.io.link import (
    CONNECT_TIMEOUT_S,
    RECONNECT_S,
    RX_CHUNK,
    TCP_MAX_CLIENTS,
    UDP_PEER_TTL_S,
    Link,
    LinkObserver,
    LinkOpenError,
    LinkStats,
    MAVLink,
    MAVLinkMessage,
    _Stream,
    fd_changes,
)
from vfo_rt.io.stream_links import SerialLink, TcpClientLink, TcpServerLink
from vfo_rt.io.udp_link import UdpLink

FORMS = (
    "tcp:HOST:PORT, tcpin:HOST:PORT, udpin:HOST:PORT (or udp:), udpout:HOST:PORT, "
    "/dev/DEVICE[,BAUD] (any absolute path) or serial:DEVICE[:BAUD]; HOST may be [IPv6]"
)
__all__ = [
    "CONNECT_TIMEOUT_S", "FORMS", "RECONNECT_S", "RX_CHUNK", "TCP_MAX_CLIENTS", "UDP_PEER_TTL_S",
    "Link", "LinkObserver", "LinkOpenError", "LinkStats", "MAVLink", "MAVLinkMessage",
    "SerialLink", "TcpClientLink", "TcpServerLink", "UdpLink", "_Stream", "fd_changes", "open_link",
]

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
