"""MAVProxy, the real ground-station program, driven headless through its standard input
against the real service and simulator processes."""

from __future__ import annotations

import queue
import shutil
import subprocess
import threading
import time
from dataclasses import replace

import pytest

from vfo_rt.core.geo import ned_to_latlon
from vfo_rt.mavlink.params import PARAM_DEFS
from vfo_rt.mission.files import builtin_mission, read_mission_file, write_mission_file
from vfo_rt.testing import Harness, free_port, start_sim

MAVPROXY = shutil.which("mavproxy.py")
HOME = (-35.363261, 149.165230)
pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install .[gcs])")


class Console:
    """MAVProxy's console: send a line, wait for a pattern in what it prints."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout: float) -> str:
        for line in self.seen:
            if text in line:
                self.seen.remove(line)
                return line
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            if text in line:
                return line
            self.seen.append(line)
        raise AssertionError(f"MAVProxy never printed {text!r}; last lines: {self.seen[-25:]}")

    def param_reads(self, name: str, shown: str, tries: int = 10) -> None:
        """`param show NAME` until it prints `shown` (its cache updates when our PARAM_VALUE
        arrives)."""
        for _ in range(tries):
            self.send(f"param show {name}")
            try:
                self.expect(shown, 1)
                return
            except AssertionError:
                continue
        raise AssertionError(f"{name} never read back as {shown!r}")


def global_mission(path) -> None:
    """SimA in a global frame about the simulator's home (MAVProxy mis-scales local x/y)."""
    items = []
    for it in read_mission_file(builtin_mission("simA")):
        lat, lon = ned_to_latlon(it.x, it.y, *HOME)
        items.append(replace(it, frame=0 if it.seq == 0 else 3, x=lat, y=lon,
                             param2=0.05 if it.seq else 0.0))
    write_mission_file(path, items)


def test_mavproxy_flies_a_mission(tmp_path):
    mission = tmp_path / "simA_global.waypoints"
    global_mission(mission)
    procs = Harness()
    mp = None
    try:
        _sim, port = start_sim(procs, "--lockstep", "--start", "0,-4,3.5",
                               f"--home={HOME[0]},{HOME[1]},584")
        gport = free_port()
        # as with QGroundControl: the service sends to the station's port, MAVProxy listens
        procs.start(["-m", "vfo_rt.cli", "run", "--vehicle", f"tcp:127.0.0.1:{port}",
                     "--gcs", f"udpout:127.0.0.1:{gport}", "--clock", "vehicle", "--no-state"])
        mp = subprocess.Popen(
            [MAVPROXY, f"--master=udpin:127.0.0.1:{gport}", "--nowait",
             f"--state-basedir={tmp_path}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=tmp_path)
        con = Console(mp)
        con.expect("Detected vehicle 1:1", 30)
        # MAVProxy tries MAVFTP first; the refusal makes it fall back to the parameter protocol
        con.expect(f"Received {len(PARAM_DEFS)} parameters", 30)
        con.send(f"wp load {mission}")
        con.expect("Sent all 6 waypoints", 15)
        con.expect("ACCEPTED", 10)
        con.send("wp list")
        listed = con.expect("p4=90.0", 15)
        assert "149.16524" in listed
        con.send("param show WP_SPEED")
        con.expect("WP_SPEED         0.4", 10)
        con.send("param set WP_SPEED 0.5")
        con.expect("Re-planned after WP_SPEED change", 10)
        con.param_reads("WP_SPEED", "WP_SPEED         0.5")
        # `fence disable` / `enable` (MAV_CMD_DO_FENCE_ENABLE): the service's FENCE_ENABLE,
        # told back to MAVProxy's parameter cache; no fence stored, so enabling fails
        con.send("fence disable")
        con.expect("DO_FENCE_ENABLE: ACCEPTED", 10)
        con.param_reads("FENCE_ENABLE", "FENCE_ENABLE     0")
        con.send("fence enable")
        con.expect("DO_FENCE_ENABLE: FAILED", 10)
        con.expect("Fence enable: no fence stored", 10)
        con.send("arm throttle")
        con.expect("COMPONENT_ARM_DISARM: ACCEPTED", 10)
        con.send("mode AUTO")  # MAVProxy sends only the mode change to start
        for seq in range(1, 6):
            con.expect(f"Reached waypoint #{seq}", 60)
        con.expect("Mission complete", 30)
    finally:
        if mp is not None:
            mp.kill()
            mp.wait(5)
            mp.stdout.close()
            mp.stdin.close()
        procs.close()
