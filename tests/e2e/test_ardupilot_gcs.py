"""A ground station that talks only to the service still sees and uses ArduPilot Rover's own
things (real SITL from ../shared/ardupilot, real MAVProxy): its parameters next to the VFO
ones, its battery and GPS, and answers to the commands the service forwards."""

from __future__ import annotations

import re
import shutil
import subprocess
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.e2e.test_mavproxy import Console
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.testing import GroundStation, Harness, ardupilot, free_port, start_service

MAVPROXY = shutil.which("mavproxy.py")
pytestmark = [
    pytest.mark.skipif(ardupilot.skip_reason() is not None, reason=ardupilot.skip_reason() or ""),
    pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install .[gcs])"),
]
SPEEDUP = 5
FW_PARAM, FW_VALUE = "ATC_STR_RAT_MAX", 95.0  # the autopilot's (steering rate, deg/s)
VFO_PARAM, VFO_VALUE = "VFO_KP", 6.5  # above VFO_ETA (3.5), as it must be


def direct(sitl: ardupilot.Sitl) -> mavutil.mavfile:
    """A pymavlink connection to the SITL's SERIAL1, beside the service (on SERIAL0)."""
    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sitl.port + 2}", source_system=250,
                                   source_component=190, autoreconnect=False)
    c.wait_heartbeat(timeout=15)
    return c


def fw_param_list(c: mavutil.mavfile, timeout_s: float = 10.0) -> set[str]:
    c.mav.param_request_list_send(1, 1)
    names: set[str] = set()
    count = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (count is None or len(names) < count):
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None:
            names.add(str(m.param_id))
            count = int(m.param_count)
    assert count is not None and len(names) == count, (count, len(names))
    return names


def fw_read(c: mavutil.mavfile, name: str) -> float:
    for _ in range(3):
        c.mav.param_request_read_send(1, 1, name.encode(), -1)
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=2,
                         condition=f"PARAM_VALUE.param_id=='{name}'")
        if m is not None:
            return float(m.param_value)
    raise AssertionError(f"the autopilot never answered a read of {name}")


def show(con: Console, name: str, value: float, tries: int = 10) -> None:
    """`param show` until MAVProxy's cache holds `value` (it follows our PARAM_VALUEs)."""
    pattern = re.compile(rf"(?:^|[\s>]){name}\s+(-?[\d.]+)")  # after MAVProxy's prompt
    for _ in range(tries):
        con.send(f"param show {name}")
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                line = con.expect(name, max(0.05, deadline - time.monotonic()))
            except AssertionError:
                break
            hit = pattern.search(line.strip())
            if hit and abs(float(hit.group(1)) - value) < 1e-4:
                return
    raise AssertionError(f"MAVProxy never showed {name} = {value}: {con.seen[-15:]}")


def status_fields(con: Console, msg: str, timeout_s: float = 20.0) -> dict[str, float]:
    """MAVProxy's `status MSG` line ('MSG {a : 1, b : 2}') as numbers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        con.send(f"status {msg}")
        try:
            line = con.expect(msg + " {", 1)
        except AssertionError:
            continue
        return {k: float(v) for k, v in re.findall(r"(\w+) : (-?[\d.]+)", line)}
    raise AssertionError(f"MAVProxy has no {msg}")


def test_mavproxy_through_the_service_sees_and_sets_the_autopilots_things(tmp_path):
    procs = Harness()
    mp = gs = fw = None
    with ardupilot.running(speedup=SPEEDUP) as sitl:
        try:
            mport = free_port()
            _svc, gport = start_service(procs, sitl.url, "--no-state",
                                        more_gcs=[f"udpout:127.0.0.1:{mport}"])
            mp = subprocess.Popen(
                [MAVPROXY, f"--master=udpin:127.0.0.1:{mport}", "--nowait",
                 f"--state-basedir={tmp_path}"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                text=True, cwd=tmp_path)
            con = Console(mp)
            fw = direct(sitl)
            fw_names = fw_param_list(fw)
            n_vfo = len(ParamStore())
            merged = n_vfo + len(fw_names - set(ParamStore().names()))
            con.expect("Detected vehicle 1:1", 30)
            t0 = time.monotonic()
            got = con.expect("Received ", 60)  # "Received N parameters" (after the FTP refusal)
            list_s = time.monotonic() - t0
            n = int(re.search(r"Received (\d+) parameters", got).group(1))
            print(f"MAVProxy through the service: {n} parameters ({len(fw_names)} ArduPilot + "
                  f"{n_vfo} VFO, {n_vfo + len(fw_names) - n} shadowed) in {list_s:.1f} s")
            assert n == merged, got
            show(con, "SCHED_LOOP_RATE", 50.0)  # the autopilot's
            show(con, VFO_PARAM, ParamStore().get(VFO_PARAM))  # the VFO's
            con.send(f"param set {FW_PARAM} {FW_VALUE:g}")
            con.send(f"param set {VFO_PARAM} {VFO_VALUE:g}")
            show(con, FW_PARAM, FW_VALUE)
            show(con, VFO_PARAM, VFO_VALUE)
            assert fw_read(fw, FW_PARAM) == pytest.approx(FW_VALUE)  # set on the autopilot
            gs = GroundStation(gport, sysid=254, harness=procs)
            gs.wait_heartbeat(30)
            assert gs.get_param(VFO_PARAM).param_value == pytest.approx(VFO_VALUE)
            with pytest.raises(AssertionError):
                fw_read(fw, VFO_PARAM)  # a VFO parameter is not the autopilot's
            # the autopilot's battery and GPS, as MAVProxy shows them
            gps = status_fields(con, "GPS_RAW_INT")
            assert gps["fix_type"] >= 3 and gps["satellites_visible"] > 0
            assert status_fields(con, "BATTERY_STATUS")["battery_remaining"] > 0
            sys_status = status_fields(con, "SYS_STATUS")
            assert sys_status["voltage_battery"] > 10000  # merged into the service's own
            # a command the service does not own: forwarded, answered to the station that asked
            ack = gs.command(mav.MAV_CMD_DO_SET_SERVO, 9, 1500, timeout=5, tries=3)
            assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
            assert (ack.target_system, ack.target_component) == (254, 190)
        finally:
            if mp is not None:
                mp.kill()
                mp.wait(5)
                mp.stdout.close()
                mp.stdin.close()
            for c in (gs, fw):
                if c is not None:
                    c.close()
            procs.close()
