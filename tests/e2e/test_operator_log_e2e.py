"""The service's log through the real entry point (`vfo-rt run` as a subprocess): link state
changes said once each with the URL and the OS error, a port in use names its link, a vfo-sim
killed and restarted gives "lost"/"back", and one whole session (tools/session_log.py) tells
the refused upload with its reason, arming, AUTO and the mission's end."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path

from tools import session_log
from vfo_rt.testing import LO, Harness, free_port, start_service

ROOT = Path(__file__).resolve().parents[2]
STAMP = r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} "  # every log line starts with its time


def lines_with(text: str, pattern: str) -> list[str]:
    return [ln for ln in text.splitlines() if re.search(pattern, ln)]


def test_an_unreachable_firmware_is_said_once_then_retried_quietly():
    port = free_port(kind=socket.SOCK_STREAM)  # nobody listens there
    url = f"tcp:{LO}:{port}"
    with Harness() as h:
        svc, _ = start_service(h, url, "--no-state")
        h.wait_for(svc, r"retrying every 0\.5 s", 15)
        time.sleep(3.0)  # six more attempts, all refused
        h.check_alive()
        out = h.output(svc)
    said = lines_with(out, re.escape(url))
    refused = [ln for ln in said if "Connection refused" in ln]
    assert len(refused) == 1, said
    assert re.search(STAMP + r"WARNING .*link " + re.escape(url) + r": cannot connect "
                     r"\(\[Errno 111\] Connection refused\); retrying every 0\.5 s$",
                     refused[0]), refused
    assert lines_with(out, r"waiting for the firmware at " + re.escape(url) + r" \(link down\)")
    assert not lines_with(out, r"\d+ ticks, cpu")  # no statistics without a firmware


def test_a_port_in_use_names_the_link():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind((LO, 0))
        url = f"udpin:{LO}:{busy.getsockname()[1]}"
        r = subprocess.run([sys.executable, "-m", "vfo_rt.cli", "run", "--no-state",
                            "--vehicle", f"tcp:{LO}:{free_port(kind=socket.SOCK_STREAM)}",
                            "--gcs", url], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert f"link {url}: cannot bind: [Errno 98] Address already in use" in r.stderr


def test_a_whole_session_tells_its_story():
    out = session_log.session(speedup=4.0, verbose=False)
    story = [ln for ln in out.splitlines() if re.match(STAMP, ln)]
    assert story, out

    def first(pattern: str, after: int = -1) -> int:
        for k, ln in enumerate(story):
            if k > after and re.search(pattern, ln):
                return k
        raise AssertionError(f"no {pattern!r} after line {after}:\n" + "\n".join(story))

    # In the order they happened, each once where it must be once.
    k = first(r"INFO +vfo_rt\.io\.links: link tcp:127\.0\.0\.1:\d+: connected$")
    k = first(r"INFO +vfo_rt\.status: Mission: 5 WP, predicted [\d.]+ s, path [\d.]+ m "
              r"[+-]\d+%$", k)
    k = first(r"INFO +vfo_rt\.status: max [\d.]+ m off at WP\d, \|w\|<=[\d.]+ rad/s$", k)
    k = first(r"ERROR +vfo_rt\.status: Mission rejected: item 2: way-point 10\.0 km from home, "
              r"over the 5\.0 km limit \(VFO_MAX_DIST\)$", k)
    k = first(r"vfo_rt\.state: arming: disarmed -> arming \(arm\)$", k)
    k = first(r"vfo_rt\.state: arming: arming -> armed \(autopilot armed in GUIDED\)$", k)
    k = first(r"vfo_rt\.state: mission: ready -> AUTO, not started \(set AUTO\)$", k)
    k = first(r"vfo_rt\.state: firmware: armed, GUIDED$", k)
    k = first(r"WARNING +vfo_rt\.io\.links: link tcp:\S+: lost \(peer closed the connection\); "
              r"retrying every 0\.5 s$", k)
    k = first(r"WARNING +vfo_rt\.status: Firmware link lost: waiting for it$", k)
    k = first(r"INFO +vfo_rt\.io\.links: link tcp:\S+: back after [\d.]+ s$", k)
    k = first(r"WARNING +vfo_rt\.status: Disarmed: firmware restarted$", k)
    k = first(r"vfo_rt\.state: arming: disarmed -> arming \(arm\)$", k)
    k = first(r"vfo_rt\.state: arming: arming -> armed \(autopilot armed in GUIDED\)$", k)
    k = first(r"INFO +vfo_rt\.status: Mission complete: tau_N [\d.]+ s$", k)
    first(r"vfo_rt\.run: stopped after \d+ ticks$", k)
    # once per change, never once per retry, and no empty statistics line
    assert len(lines_with(out, r"Connection refused")) <= 1, story
    assert len(lines_with(out, r": lost \(")) == 1
    assert not lines_with(out, r" 0 ticks, cpu")
