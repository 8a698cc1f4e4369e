"""The service without sockets: fake links implementing the Link interface, the simulator's
sans-IO `Vehicle` as the firmware, a manual clock (SimClock), and svc.tick() called directly.

Each `Rig.tick()` is one lockstep period: the firmware integrates and publishes, the service
ticks, then the firmware takes what the service sent (its answers arrive on the next tick).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from firmware_sim import telemetry as tm
from firmware_sim.vehicle import Vehicle, VehicleConfig
from vfo_rt.core.plant import IdealPlant
from vfo_rt.io.clock import SimClock
from vfo_rt.io.links import Link
from vfo_rt.mavlink.modes import AUTO, GUIDED, HOLD
from vfo_rt.mission.files import builtin_mission, read_mission_file
from vfo_rt.mission.items import MissionItem, to_mission_item_int
from vfo_rt.service.service import Service, ServiceConfig

FW = mav.MAVLink(None, srcSystem=1, srcComponent=1)
GCS = mav.MAVLink(None, srcSystem=255, srcComponent=190)
POSE = frozenset({"ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"})
START = (0.0, -4.0, 3.5)  # the paper's initial pose (theta, x, y)


def stamped(enc: mav.MAVLink, msg: Any) -> Any:
    """Give a message its header (source ids, seq) as if it had come off the wire."""
    msg.pack(enc)
    return msg


class FakeLink(Link):
    """The Link interface over lists: poll() returns `inbox`, send() records into `sent`."""

    def __init__(self, source_system: int, source_component: int) -> None:
        super().__init__("fake:", source_system, source_component)
        self.inbox: list[Any] = []
        self.sent: list[Any] = []
        self._wire = mav.MAVLink(None)
        self._wire.robust_parsing = True
        self._connected_now()  # on_connect fires at the first poll, as for a real link

    def fileno(self) -> int | None:
        return None

    def _poll(self, now_s: float, max_bytes: int, out: list[Any]) -> None:
        if self.connected:
            out.extend(self.inbox)
        self.inbox.clear()

    def _write(self, data: bytes) -> bool:
        """What went out, as the far end decodes it (the service refills some messages)."""
        if self.connected:
            self.sent += [m for m in self._wire.parse_buffer(bytes(data)) or ()
                          if m.get_type() != "BAD_DATA"]
        return self.connected

    def _close_transport(self) -> None:
        pass

    def drop(self) -> None:
        self.connected = False

    def come_back(self) -> None:
        self._connected_now()


def new_vehicle(start: tuple[float, float, float] = START) -> Vehicle:
    return Vehicle(VehicleConfig(guided_timeout_s=3.0), IdealPlant(*start))


def sim_a() -> list[MissionItem]:
    return read_mission_file(builtin_mission("simA"))


class Rig:
    def __init__(self, state_dir: Path | None = None, rate_hz: float = 50.0,
                 start: tuple[float, float, float] = START, profile: int | None = 0,
                 planning: str = "inline") -> None:
        self.period_ms = round(1000.0 / rate_hz)
        self.clock = SimClock(100.0)
        self.veh = FakeLink(1, 191)
        self.gcs = FakeLink(1, 1)
        self.svc = Service(ServiceConfig(rate_hz=rate_hz, state_dir=state_dir, planning=planning),
                           self.veh,
                           [self.gcs], clock=self.clock, wall=self.clock)
        self.sim = new_vehicle(start)
        self.block_pose = False  # drop the firmware's pose messages (odometry loss)
        self.silent = False  # drop everything the firmware sends (an autopilot still booting)
        self.intercept: Callable[[Any], list[Any] | None] | None = None  # fake firmware answers
        self.got: list[Any] = []  # everything the service sent to the ground station
        self.fw_got: list[Any] = []  # everything it sent to the firmware
        self._to_fw_inbox(self.sim.start())
        if profile is not None:
            self.svc.params.set("VFO_PROFILE", profile)

    # ---- the lockstep ------------------------------------------------------------------
    def _to_fw_inbox(self, msgs: list[Any]) -> None:
        for m in msgs:
            if self.silent or (self.block_pose and m.get_type() in POSE):
                continue
            self.veh.inbox.append(stamped(FW, m))

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.advance(self.period_ms / 1000.0)
            self._to_fw_inbox(self.sim.step(self.period_ms))
            self.svc.tick(self.clock.now(), self.clock.now())
            sent, self.veh.sent = self.veh.sent, []
            self.fw_got += sent
            for m in sent:
                answer = self.intercept(m) if self.intercept else None
                self._to_fw_inbox(answer if answer is not None else self.sim.handle(m))
            self.got += self.gcs.sent
            self.gcs.sent.clear()

    def tick_until(self, cond: Callable[[], bool], max_ticks: int = 5000) -> int:
        for k in range(max_ticks):
            if cond():
                return k
            self.tick()
        raise AssertionError("condition not reached")

    # ---- ground station ----------------------------------------------------------------
    def send(self, msg: Any) -> None:
        self.gcs.inbox.append(stamped(GCS, msg))

    def msgs(self, mtype: str, since: int = 0) -> list[Any]:
        return [m for m in self.got[since:] if m.get_type() == mtype]

    def texts(self, since: int = 0) -> list[str]:
        return [m.text for m in self.msgs("STATUSTEXT", since)]

    def command(self, cmd: int, *params: float, ticks: int = 1) -> Any:
        mark = len(self.got)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.send(mav.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        self.tick(ticks)
        acks = [m for m in self.msgs("COMMAND_ACK", mark) if m.command == cmd]
        assert len(acks) == 1, acks
        return acks[0]

    def arm(self, force: bool = False, max_ticks: int = 10) -> int:
        """Arm as a station does: the first COMMAND_ACK is IN_PROGRESS (the firmware has not
        answered yet) or final; after IN_PROGRESS exactly one final ACK follows."""
        mark = len(self.got)
        self.send(mav.MAVLink_command_long_message(
            1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196 if force else 0, 0, 0, 0, 0, 0))
        for _ in range(max_ticks):
            self.tick()
            acks = [m.result for m in self.msgs("COMMAND_ACK", mark)
                    if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM]
            if acks and acks[-1] != mav.MAV_RESULT_IN_PROGRESS:
                assert acks[:-1] in ([], [mav.MAV_RESULT_IN_PROGRESS]), acks
                return acks[-1]
        raise AssertionError(f"no final arm ACK in {max_ticks} ticks: {acks}")

    def disarm(self) -> int:
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result

    def set_mode(self, mode: int) -> int:
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            mode).result

    def set_param(self, name: str, value: float) -> Any:
        mark = len(self.got)
        self.send(mav.MAVLink_param_set_message(1, 1, name.encode(), value,
                                                mav.MAV_PARAM_TYPE_REAL32))
        self.tick()
        vals = [m for m in self.msgs("PARAM_VALUE", mark) if m.param_id == name]
        assert len(vals) == 1
        return vals[0]

    def upload(self, items: list[MissionItem], stop_after: int | None = None,
               max_ticks: int = 200) -> Any:
        """The real protocol, one tick per exchange. stop_after=k: send items 0..k-1 only,
        then go silent; returns the MISSION_ACK (None if none came within max_ticks)."""
        mark = len(self.got)
        self.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
        for _ in range(max_ticks):
            self.tick()
            new = self.got[mark:]
            mark = len(self.got)
            for m in new:
                t = m.get_type()
                if t == "MISSION_ACK":
                    return m
                if t == "MISSION_REQUEST_INT" and (stop_after is None or m.seq < stop_after):
                    self.send(to_mission_item_int(items[m.seq], 1, 1))
        return None

    # ---- what the firmware got ---------------------------------------------------------
    def setpoints(self, since: int = 0) -> list[Any]:
        return [m for m in self.fw_got[since:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


# ==========================================================================================

ACC, DEN, UNS = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED


@pytest.fixture
def rig() -> Rig:
    r = Rig()
    r.tick(5)  # streams requested, odometry flowing
    return r


@pytest.fixture
def loaded(rig: Rig) -> Rig:
    assert rig.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    return rig


def driving(r: Rig, ticks: int = 50) -> Rig:
    assert r.arm() == ACC
    assert r.set_mode(AUTO) == ACC
    r.tick(ticks)
    return r


def heartbeat(r: Rig):
    return r.svc.streams.heartbeat()


# ---- commands ---------------------------------------------------------------------------

def test_arm_needs_odometry_and_puts_the_firmware_in_guided_armed():
    r = Rig()
    r.block_pose = True
    r.veh.inbox.clear()  # not even the first sample
    r.tick(3)
    ack = r.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == DEN and ack.target_system == 255 and ack.target_component == 190
    assert any("no odometry" in t for t in r.texts())
    # force-arm (param2 21196) skips the check
    assert r.arm(force=True) == ACC
    assert r.disarm() == ACC
    r.block_pose = False
    r.tick(3)
    assert r.arm() == ACC and r.svc.armed
    r.tick(2)
    assert r.sim.armed and r.sim.mode == GUIDED
    assert r.arm() == ACC  # arming twice is fine
    assert r.disarm() == ACC and not r.svc.armed
    r.tick(2)
    assert not r.sim.armed and r.sim.mode == HOLD


def test_mission_start_and_modes(rig: Rig):
    r = rig
    assert r.command(mav.MAV_CMD_MISSION_START).result == DEN  # no mission
    assert r.set_mode(AUTO) == DEN  # no mission
    assert r.set_mode(3) == DEN  # not a mode we have
    assert r.set_mode(GUIDED) == ACC and heartbeat(r).custom_mode == GUIDED
    assert r.set_mode(HOLD) == ACC
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert r.command(mav.MAV_CMD_MISSION_START).result == DEN  # not armed
    assert r.arm() == ACC
    assert r.command(mav.MAV_CMD_MISSION_START).result == ACC
    assert heartbeat(r).custom_mode == AUTO
    r.tick(10)
    assert r.svc.driving and any(abs(sp.vx) > 0.01 for sp in r.setpoints()[-5:])
    # DO_SET_MODE needs the custom-mode flag
    assert r.command(mav.MAV_CMD_DO_SET_MODE, 0, HOLD).result == DEN


def test_set_mode_message_is_acked_like_ardupilot(loaded: Rig):
    r = loaded
    mark = len(r.got)
    r.send(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO))
    r.tick()
    acks = r.msgs("COMMAND_ACK", mark)
    assert [(a.command, a.result) for a in acks] == [(mav.MAVLINK_MSG_ID_SET_MODE, ACC)]
    assert r.svc.mode == AUTO
    r.send(mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3))
    r.tick()
    assert r.msgs("COMMAND_ACK", mark)[-1].result == DEN and r.svc.mode == AUTO


def test_request_message_and_intervals(rig: Rig):
    r = rig
    mark = len(r.got)
    assert r.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == ACC
    (ver,) = r.msgs("AUTOPILOT_VERSION", mark)
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    mark = len(r.got)
    # the simulator has answered GPS_GLOBAL_ORIGIN by now: home is known
    assert r.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION).result == ACC
    (home,) = r.msgs("HOME_POSITION", mark)
    assert home.latitude == round(r.sim.cfg.home.lat_deg * 1e7)
    assert r.command(mav.MAV_CMD_REQUEST_MESSAGE, 99999).result == UNS
    # SET_MESSAGE_INTERVAL: ATTITUDE at 50 Hz, then off
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 20000).result == ACC
    mark = len(r.got)
    r.tick(50)  # 1 s
    assert len(r.msgs("ATTITUDE", mark)) >= 45
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1).result == ACC
    mark = len(r.got)
    r.tick(20)
    assert r.msgs("ATTITUDE", mark) == []
    mark = len(r.got)
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1000).result == UNS
    assert r.command(mav.MAV_CMD_REQUEST_MESSAGE, 99999).result == UNS
    assert r.msgs("STATUSTEXT", mark) == []  # a station's probe: the ACK says it, quietly
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -5).result == DEN
    assert [t.text for t in r.msgs("STATUSTEXT", mark)] == ["Bad message interval"]


def test_default_streams_keep_their_rates_and_a_faster_one_starts_at_once(rig: Rig):
    r = rig
    r.tick(50)
    mark = len(r.got)
    r.tick(100)  # 2 s at 50 Hz; the telemetry job skips the runs when nothing is due
    counts = {t: len(r.msgs(t, mark)) for t in ("LOCAL_POSITION_NED", "ATTITUDE",
                                                 "GLOBAL_POSITION_INT", "SYS_STATUS")}
    assert counts == {"LOCAL_POSITION_NED": 20, "ATTITUDE": 20, "GLOBAL_POSITION_INT": 10,
                      "SYS_STATUS": 2}, counts
    # asked for 50 Hz just after a 10 Hz run: it goes out in the ticks that follow, not only
    # at the next 10 Hz slot 100 ms later
    for _ in range(10):
        mark = len(r.got)
        r.tick(1)
        if r.msgs("LOCAL_POSITION_NED", mark):
            break
    mark = len(r.got)
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SYS_STATUS,
                     20000, ticks=2).result == ACC
    assert len(r.msgs("SYS_STATUS", mark)) >= 1
    assert r.msgs("LOCAL_POSITION_NED", mark) == []  # still inside the 10 Hz streams' gap


def test_unknown_command_is_unsupported(rig: Rig):
    for cmd in (mav.MAV_CMD_NAV_TAKEOFF, 31000, mav.MAV_CMD_DO_REPOSITION):
        assert rig.command(cmd).result == UNS


def test_do_set_mission_current(loaded: Rig):
    r = loaded
    mark = len(r.got)
    assert r.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 3).result == ACC
    assert r.msgs("MISSION_CURRENT", mark)[0].seq == 3
    assert r.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 9).result == DEN
    driving(r, 10)
    assert r.svc.ctl.status.segment == 3  # AUTO starts at the current item
    assert r.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 5).result == ACC
    r.tick()
    assert r.svc.ctl.status.segment == 5 and r.svc.driving


# ---- starting, stopping -------------------------------------------------------------------

def test_auto_while_armed_starts_the_mission_mavproxy_style(loaded: Rig):
    r = driving(loaded)
    assert r.texts().count("AUTO: mission started") == 1
    assert r.svc.ctl.status.t_s > 0.5
    hb = heartbeat(r)
    assert hb.custom_mode == AUTO and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_mavsdk_mode_then_mission_start_starts_once(loaded: Rig):
    r = loaded
    assert r.arm() == ACC
    mark = len(r.got)
    # MAVSDK: the mode change, then MISSION_START right behind it (same tick, then later)
    r.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, AUTO, 0, 0, 0, 0, 0))
    r.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
    r.tick(100)
    assert [a.result for a in r.msgs("COMMAND_ACK", mark)] == [ACC, ACC]
    t_before = r.svc.ctl.status.t_s
    assert r.command(mav.MAV_CMD_MISSION_START).result == ACC  # running: left alone
    assert r.svc.ctl.status.t_s > t_before  # not restarted (time keeps counting)
    assert r.texts(mark).count("AUTO: mission started") == 1
    # naming another item does jump there
    assert r.command(mav.MAV_CMD_MISSION_START, 4).result == ACC
    assert r.svc.ctl.status.segment == 4


def test_auto_before_arming_starts_on_arming(loaded: Rig):
    r = loaded
    assert r.set_mode(AUTO) == ACC
    r.tick(10)
    assert not r.svc.driving and all(sp.vx == 0 for sp in r.setpoints())
    assert r.arm() == ACC
    r.tick(10)
    assert r.svc.driving and abs(r.setpoints()[-1].vx) > 0.01


def test_hold_stops_and_auto_resumes_where_it_was(loaded: Rig):
    r = driving(loaded, 400)  # past way-point 1
    seg = r.svc.ctl.status.segment
    assert seg >= 2
    assert r.set_mode(HOLD) == ACC
    mark = len(r.fw_got)
    r.tick(5)
    assert all(sp.vx == 0 and sp.yaw_rate == 0 for sp in r.setpoints(mark))
    assert r.sim.armed and r.sim.mode == GUIDED  # armed: the firmware stays GUIDED, held at 0
    assert r.set_mode(AUTO) == ACC
    r.tick(3)
    assert r.svc.ctl.status.segment == seg and r.svc.driving
    assert any(t.startswith(f"AUTO: resuming toward #{seg}") for t in r.texts())
    r.tick_until(lambda: r.svc.mission_done)
    assert [m.seq for m in r.msgs("MISSION_ITEM_REACHED")] == [1, 2, 3, 4, 5]


def test_disarm_stops_and_tells_the_firmware(loaded: Rig):
    r = driving(loaded)
    mark = len(r.fw_got)
    assert r.disarm() == ACC
    sps = r.setpoints(mark)
    assert sps and sps[0].vx == 0 and sps[0].yaw_rate == 0
    cmds = [(m.command, m.param1, m.param2) for m in r.fw_got[mark:] if m.get_type() == "COMMAND_LONG"]
    assert (mav.MAV_CMD_DO_SET_MODE, 1, HOLD) in cmds
    assert (mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0) in cmds
    r.tick(2)
    assert not r.sim.armed and r.sim.mode == HOLD
    assert heartbeat(r).custom_mode == HOLD and not heartbeat(r).base_mode & 128
    mark = len(r.fw_got)
    r.tick(10)
    assert r.setpoints(mark) == []  # wall clock: disarmed sends no setpoints at all


def test_a_finished_mission_restarts_on_auto(loaded: Rig):
    r = driving(loaded)
    r.tick_until(lambda: r.svc.mission_done)
    assert heartbeat(r).custom_mode == HOLD
    mark = len(r.got)
    assert r.set_mode(AUTO) == ACC
    r.tick()
    assert r.msgs("MISSION_CURRENT", mark)[0].seq == 1
    assert r.svc.ctl.status.segment == 1 and r.svc.driving


# ---- failsafes ------------------------------------------------------------------------------

def test_odometry_timeout_stops_and_the_mission_resumes(loaded: Rig):
    r = driving(loaded, 400)
    seg, passed = r.svc.ctl.status.segment, list(r.svc.ctl.status.passed)
    r.block_pose = True
    mark, fmark = len(r.got), len(r.fw_got)
    r.tick(15)  # 0.3 s > VFO_ODOM_TMO 0.1 s
    assert any(t.startswith("Odometry lost") for t in r.texts(mark))
    sps = r.setpoints(fmark)
    assert sps[-1].vx == 0 and sps[-1].yaw_rate == 0
    assert heartbeat(r).system_status == mav.MAV_STATE_CRITICAL
    assert r.arm() == ACC  # already armed: stays armed
    r.block_pose = False
    r.tick(10)
    assert any(t.startswith("Odometry back: resuming") for t in r.texts(mark))
    assert r.svc.ctl.status.segment == seg and r.svc.ctl.status.passed[: len(passed)] == passed
    assert abs(r.setpoints()[-1].vx) > 0.01
    r.tick_until(lambda: r.svc.mission_done)
    assert [m.seq for m in r.msgs("MISSION_ITEM_REACHED")] == [1, 2, 3, 4, 5]


def test_arm_is_refused_while_odometry_is_lost(loaded: Rig):
    r = loaded
    r.block_pose = True
    r.tick(10)
    assert r.arm() == DEN


def test_firmware_refusing_to_arm_disarms_the_service(loaded: Rig):
    r = loaded

    def refuse(m):
        if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            return [mav.MAVLink_command_ack_message(m.command, mav.MAV_RESULT_FAILED, 0, 0, 1, 191)]
        return None

    r.intercept = refuse
    mark = len(r.got)
    assert r.arm() == mav.MAV_RESULT_FAILED  # the firmware's own answer, after IN_PROGRESS
    assert [m.result for m in r.msgs("COMMAND_ACK", mark)] == [
        mav.MAV_RESULT_IN_PROGRESS, mav.MAV_RESULT_FAILED]
    assert not r.svc.armed and not heartbeat(r).base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert "Arm: autopilot refused (FAILED)" in r.texts()


def test_firmware_not_confirming_arming_times_out(loaded: Rig):
    r = loaded
    r.intercept = lambda m: [] if m.get_type() == "COMMAND_LONG" else None  # no answer at all
    assert r.set_mode(AUTO) == ACC
    assert r.arm(max_ticks=400) == mav.MAV_RESULT_FAILED  # ENGAGE_TRIES at the upkeep rate
    assert "Arm: autopilot did not confirm armed in GUIDED" in r.texts()
    hb = heartbeat(r)
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and not r.setpoints()[-1].vx


def test_arming_shows_neither_armed_nor_auto_until_the_firmware_confirms(loaded: Rig):
    r = loaded
    assert r.set_mode(AUTO) == ACC
    r.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                            1, 0, 0, 0, 0, 0, 0))
    r.tick()  # the firmware has the commands, not yet answered
    assert [m.result for m in r.msgs("COMMAND_ACK")][-1] == mav.MAV_RESULT_IN_PROGRESS
    hb = heartbeat(r)
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == HOLD
    r.tick(2)
    assert r.msgs("COMMAND_ACK")[-1].result == ACC
    hb = heartbeat(r)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == AUTO


def test_firmware_disarming_by_itself_disarms_the_service(loaded: Rig):
    r = driving(loaded)
    r.sim.armed = False  # e.g. the pilot's RC switch
    r.tick(60)  # the next heartbeat tells
    assert not r.svc.armed and heartbeat(r).custom_mode == HOLD
    assert any("firmware disarmed" in t for t in r.texts())


def test_firmware_leaving_guided_holds_and_auto_asks_again(loaded: Rig):
    r = driving(loaded)
    seg = r.svc.ctl.status.segment
    r.sim.mode = 0  # the pilot switched the firmware to MANUAL
    r.tick(60)
    hb = heartbeat(r)  # neither AUTO nor armed while the autopilot is out of GUIDED
    assert hb.custom_mode == HOLD and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert "Autopilot in MANUAL: stopped, AUTO resumes" in r.texts()
    assert r.sim.mode == 0  # not fought over
    assert r.set_mode(AUTO) == ACC  # an explicit AUTO asks for GUIDED again
    r.tick(3)
    assert r.sim.mode == GUIDED and r.svc.driving and heartbeat(r).custom_mode == AUTO
    assert r.svc.ctl.status.segment == seg  # resumed where it was


def test_firmware_reboot_disarms_and_a_new_start_carries_on(loaded: Rig):
    r = driving(loaded, 400)
    seg = r.svc.ctl.status.segment
    r.sim = new_vehicle((0.3, -3.0, 3.0))  # rebooted: clock back to 0, disarmed, HOLD
    r.veh.drop()
    r.tick(30)
    assert r.svc.armed and r.svc.odom_lost  # stopped, waiting: a drop alone is no reboot
    assert any("Firmware link lost" in t for t in r.texts())
    mark = len(r.fw_got)
    r.veh.come_back()
    r.tick(30)
    assert not r.svc.armed  # its clock went back to 0: it rebooted
    assert any("Disarmed: firmware restarted" in t for t in r.texts())
    asked = [m.param1 for m in r.fw_got[mark:] if m.get_type() == "COMMAND_LONG"
             and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert mav.MAVLINK_MSG_ID_ODOMETRY in asked  # streams asked for again
    assert r.svc.fw.odom.t_s < 2.0  # the new time base
    assert r.arm() == ACC and r.set_mode(AUTO) == ACC
    r.tick(3)
    assert r.sim.armed and r.sim.mode == GUIDED and r.svc.driving
    assert r.svc.ctl.status.segment == seg  # the current item survives the reboot
    r.tick_until(lambda: r.svc.mission_done)


def test_firmware_clock_going_back_is_a_reboot(loaded: Rig):
    r = driving(loaded)
    r.sim.now_ms = 0  # reboot without the link dropping (e.g. a serial line)
    r.sim.streams._next = dict.fromkeys(r.sim.streams._next, 0)
    r.tick(3)
    assert not r.svc.armed
    assert "Firmware restarted" in r.texts()


def test_a_reboot_on_the_same_link_fetches_the_firmware_parameters_again(loaded: Rig):
    """Its clock goes back with no link drop (a serial line): the list is asked for again
    and a value that changed across the reboot reaches the station; before the fix the cache
    kept the old one and nothing was asked."""
    fw_params = {"SCHED_LOOP_RATE": 50.0, "GUID_TIMEOUT": 3.0}
    asks: list[float] = []

    def autopilot(m: Any) -> list[Any] | None:
        if m.get_type() != "PARAM_REQUEST_LIST":
            return None
        asks.append(r.clock.now())
        return [mav.MAVLink_param_value_message(n.encode(), v, mav.MAV_PARAM_TYPE_REAL32,
                                                len(fw_params), i)
                for i, (n, v) in enumerate(fw_params.items())]

    r = loaded
    r.intercept = autopilot
    r.veh.drop()  # a reconnect: the fetch at link-up, with the autopilot answering
    r.tick(30)
    r.veh.come_back()
    r.tick(100)
    assert asks and r.svc.param_merge.fw["GUID_TIMEOUT"].value == 3.0
    driving(r)
    n_asks, mark = len(asks), len(r.got)
    fw_params["GUID_TIMEOUT"] = 5.0
    r.sim.now_ms = 0  # reboot without the link dropping
    r.sim.streams._next = dict.fromkeys(r.sim.streams._next, 0)
    r.tick(20)
    assert "Firmware restarted" in r.texts(mark)
    assert len(asks) == n_asks + 1  # asked again, once
    told = [m for m in r.msgs("PARAM_VALUE", mark) if m.param_id == "GUID_TIMEOUT"]
    assert [m.param_value for m in told] == [5.0]
    assert not [m for m in r.msgs("PARAM_VALUE", mark) if m.param_id == "SCHED_LOOP_RATE"]


def test_a_reboot_read_with_its_disarmed_heartbeat_is_told_as_a_reboot(loaded: Rig):
    r = driving(loaded)
    mark = len(r.got)
    r.sim.now_ms = 0  # rebooted between two reads: clock back to 0, disarmed
    r.sim.armed = False
    # everything due at once, the disarmed HEARTBEAT ahead of the sample that shows the reboot
    hb = mav.MAVLINK_MSG_ID_HEARTBEAT
    r.sim.streams._next = {hb: 0, **dict.fromkeys(r.sim.streams._next, 0)}
    r.tick(3)
    assert not r.svc.armed
    texts = r.texts(mark)
    assert "Disarmed: firmware restarted" in texts, texts
    assert not any("firmware disarmed" in t for t in texts), texts


def _back_with_a_lone_disarmed_heartbeat(r: Rig) -> int:
    """The link drops and comes back; the first read after it holds only the firmware's
    disarmed HEARTBEAT (a stream phase that puts it ahead of the next sample). Returns the
    mark in r.got from where the link came back."""
    r.veh.drop()
    r.tick(30)
    assert r.svc.armed and r.svc.odom_lost
    mark = len(r.got)
    r.veh.come_back()
    r.sim.armed = False
    r.block_pose = True  # this read: the heartbeat alone
    r.veh.inbox.append(stamped(FW, tm.heartbeat(r.sim.mode, False)))
    r.tick()
    r.block_pose = False
    return mark


@pytest.mark.parametrize("rebooted, told, not_told", [
    (True, "Disarmed: firmware restarted", "firmware disarmed"),  # its clock went back to 0
    (False, "Disarmed: firmware disarmed", "restarted"),  # the same firmware, disarmed
])
def test_a_disarm_seen_after_a_drop_before_the_first_sample_is_told_with_that_sample(
        loaded: Rig, rebooted: bool, told: str, not_told: str):
    r = driving(loaded, 400)
    if rebooted:
        r.sim = new_vehicle((0.3, -3.0, 3.0))  # rebooted while the link was down
    mark = _back_with_a_lone_disarmed_heartbeat(r)
    assert r.svc.armed  # not told yet: the first sample says whether it rebooted
    r.tick(10)
    assert not r.svc.armed
    texts = r.texts(mark)
    assert told in texts, texts
    assert not any(not_told in t for t in texts), texts


def test_a_disarm_held_for_a_first_sample_that_never_comes_is_told_after_a_second(
        loaded: Rig):
    r = driving(loaded, 400)
    mark = _back_with_a_lone_disarmed_heartbeat(r)
    r.block_pose = True  # and no odometry after it either
    r.tick(round(0.5 * 50))
    assert r.svc.armed  # still waiting for the sample that would tell why
    r.tick(round(0.7 * 50))
    assert not r.svc.armed
    assert "Disarmed: firmware disarmed" in r.texts(mark)


# ---- missions and parameters while driving --------------------------------------------------

def test_upload_while_driving_replaces_atomically_and_continues(loaded: Rig):
    r = driving(loaded, 700)
    seg = r.svc.ctl.status.segment
    assert seg == 3
    old_plan = r.svc.ctl.plan
    new = list(sim_a())
    new[4] = replace(new[4], x=1.2, y=0.8)
    new[5] = replace(new[5], x=1.8, y=1.4)
    # half of an upload: the old mission keeps driving
    ack = r.upload(new, stop_after=3, max_ticks=3)
    assert ack is None and r.svc.ctl.plan is old_plan and r.svc.driving
    mark = len(r.got)
    assert r.upload(new).type == mav.MAV_MISSION_ACCEPTED
    assert r.svc.ctl.plan is not old_plan and r.svc.driving
    assert r.svc.ctl.status.segment == seg
    assert r.msgs("MISSION_CURRENT", mark)[0].seq == 3
    assert r.svc.missions.current_seq == 3
    r.tick_until(lambda: r.svc.mission_done)
    assert math.hypot(r.sim.plant.x - 1.8, r.sim.plant.y - 1.4) < 0.01
    assert [m.seq for m in r.msgs("MISSION_ITEM_REACHED")] == [1, 2, 3, 4, 5]


def test_upload_that_stops_half_way_times_out_and_changes_nothing(loaded: Rig):
    r = loaded
    before = r.svc.missions.mission
    new = [replace(it, x=it.x + 1) for it in sim_a()]
    ack = r.upload(new, stop_after=3, max_ticks=150)  # 3 s of silence
    assert ack is not None and ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    assert r.svc.missions.mission == before
    assert any("timed out" in t for t in r.texts())


def test_gain_changes_replan(loaded: Rig):
    r = driving(loaded, 400)
    seg = r.svc.ctl.status.segment
    assert r.set_param("VFO_KP", 6.0).param_value == pytest.approx(6.0)
    assert r.svc.ctl.plan.kp == pytest.approx(6.0)
    assert r.set_param("VFO_ETA", 3.0).param_value == pytest.approx(3.0)
    assert r.svc.ctl.plan.eta == pytest.approx(3.0)
    assert r.svc.ctl.status.segment == seg and r.svc.driving
    assert sum("Re-planned" in t for t in r.texts()) == 2
    r.tick_until(lambda: r.svc.mission_done)


def test_refused_param_set_answers_the_unchanged_value(rig: Rig):
    v = rig.set_param("VFO_ETA", 6.0)  # must stay < VFO_KP 5
    assert v.param_value == pytest.approx(3.5)
    assert any("VFO_ETA not set" in t for t in rig.texts())
    assert rig.set_param("WP_SPEED", 99.0).param_value == pytest.approx(0.4)


def test_odom_timeout_parameter_applies(loaded: Rig):
    r = driving(loaded)
    r.set_param("VFO_ODOM_TMO", 1.0)
    r.block_pose = True
    r.tick(25)  # 0.5 s: still within the new timeout
    assert not r.svc.odom_lost
    r.tick(30)
    assert r.svc.odom_lost


# ---- what goes out --------------------------------------------------------------------------

def test_setpoints_answer_their_sample(loaded: Rig):
    r = driving(loaded, 20)
    sp = r.setpoints()[-1]
    assert sp.time_boot_ms == r.svc.fw.odom.time_boot_ms
    assert sp.coordinate_frame == mav.MAV_FRAME_BODY_NED
    assert sp.type_mask == 0x05E7
    assert (sp.target_system, sp.target_component) == (1, 1)
    st = r.svc.ctl.status
    assert sp.vx == pytest.approx(st.u2_mps, rel=1e-6) and sp.yaw_rate == pytest.approx(st.u1_radps, rel=1e-6)
    assert sp.get_srcComponent() == 191


def test_heartbeat(rig: Rig):
    hb = heartbeat(rig)
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == HOLD and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    rig.tick(60)
    streamed = [m for m in rig.msgs("HEARTBEAT") if m.get_srcComponent() == 1]
    assert streamed and streamed[-1].get_srcSystem() == 1


def test_nav_controller_output_and_vehicle_time(loaded: Rig):
    r = driving(loaded, 100)
    st = r.svc.ctl.status
    nav = r.svc.streams.nav_output()
    assert nav.nav_bearing == round(math.degrees(math.remainder(st.theta_a_rad, 2 * math.pi)))
    assert nav.wp_dist == round(st.e_norm_m)
    assert nav.xtrack_error == pytest.approx(st.xtrack_m, abs=1e-5)
    tb = r.svc.fw.odom.time_boot_ms
    assert tb < 10_000  # the firmware's clock, not the service's wall clock (100 s)
    for m in (r.msgs("LOCAL_POSITION_NED")[-1], r.msgs("ATTITUDE")[-1],
              r.msgs("GLOBAL_POSITION_INT")[-1]):
        assert abs(m.time_boot_ms - tb) <= 200 and m.time_boot_ms < 10_000


def test_mission_current_and_item_reached_for_each_way_point(loaded: Rig):
    r = driving(loaded)
    r.tick_until(lambda: r.svc.mission_done)
    reached = r.msgs("MISSION_ITEM_REACHED")
    assert [m.seq for m in reached] == [1, 2, 3, 4, 5]
    changes = []
    for m in r.msgs("MISSION_CURRENT"):
        if not changes or changes[-1] != m.seq:
            changes.append(m.seq)
    assert changes[-5:] == [1, 2, 3, 4, 5]
    assert r.msgs("MISSION_CURRENT")[-1].mission_state == mav.MISSION_STATE_COMPLETE
    times = [float(m.group(1)) for t in r.texts() if (m := re.search(r"#\d at ([\d.]+) s", t))]
    assert times == sorted(times) and times[-1] == pytest.approx(39.6, abs=0.5)


def test_loop_statistics_on_request(rig: Rig):
    r = rig
    for k in range(200):
        r.svc.stats.record(1e-4 * (k % 10), 2e-4)
    mark = len(r.got)
    assert r.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_STATUSTEXT).result == ACC
    (text,) = r.texts(mark)
    assert re.fullmatch(r"Loop err p99 0\.90ms tick p99 0\.20ms ovr 0", text), text
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
                     100_000).result == ACC
    mark = len(r.got)
    r.tick(50)
    named = r.msgs("NAMED_VALUE_FLOAT", mark)
    by_name = {m.name: m for m in named}
    assert set(by_name) == {"LOOP_P99", "TICK_P99", "LOOP_OVR", "ODOM_AGE"}
    assert 8 <= len(named) / 4 <= 11  # 10 Hz
    assert by_name["LOOP_P99"].value == pytest.approx(0.9, rel=1e-3)
    assert 0.0 <= by_name["ODOM_AGE"].value <= 40.0  # ms
    assert by_name["ODOM_AGE"].time_boot_ms == pytest.approx(r.svc.fw.odom.time_boot_ms, abs=200)
    assert r.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
                     -1).result == ACC
    mark = len(r.got)
    r.tick(20)
    assert r.msgs("NAMED_VALUE_FLOAT", mark) == []


def test_odometry_makes_the_pose_streams_slow_down(rig: Rig):
    intervals = {}
    for m in rig.fw_got:
        if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            intervals[int(m.param1)] = m.param2
    assert intervals[mav.MAVLINK_MSG_ID_ODOMETRY] == 20000
    assert intervals[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 0  # back to default


# ---- persistence ------------------------------------------------------------------------------

def test_state_survives_a_new_service(tmp_path):
    r = Rig(state_dir=tmp_path)
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    r.set_param("WP_SPEED", 0.3)
    r.svc.close()
    r2 = Rig(state_dir=tmp_path, profile=None)
    assert r2.svc.missions.mission == r.svc.missions.mission
    assert r2.svc.params.get("WP_SPEED") == pytest.approx(0.3)
    assert r2.svc.ctl is not None and not r2.svc.armed and r2.svc.mode == HOLD
    r2.svc.close()


def test_a_global_mission_restores_before_the_firmware_tells_its_origin(tmp_path):
    r = Rig(state_dir=tmp_path)
    r.tick(5)
    lat0, lon0 = r.svc.fw.origin_latlon
    items = [MissionItem(0, mav.MAV_FRAME_GLOBAL, 16, x=0.0, y=0.0)]  # home row left at 0, 0
    for k, (n, e) in enumerate([(2.0, 0.0), (2.0, 2.0)], start=1):
        items.append(MissionItem(k, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, param2=0.05,
                                 x=lat0 + n / 111_000, y=lon0 + e / 91_000))
    assert r.upload(items).type == mav.MAV_MISSION_ACCEPTED
    r.svc.close()
    clock_only = Service(ServiceConfig(state_dir=tmp_path), r.veh, [r.gcs])
    assert clock_only.ctl is not None and clock_only.route.n_waypoints == 2
    clock_only.close()


def test_odometry_timeout_follows_the_received_rate_and_the_rate_is_the_services_word():
    r = Rig(rate_hz=10.0)  # 10 Hz poses: 0.1 s between samples, VFO_ODOM_TMO is 0.1 s
    r.tick(200)
    assert r.svc._odom_tmo == pytest.approx(3.0 / r.svc.fw.rates.wall_hz)
    assert r.svc._odom_tmo > float(r.svc.params.get("VFO_ODOM_TMO"))
    assert "Pose 10 Hz via ODOMETRY (want 10)" in r.texts()  # not "fw: ..."
    assert r.svc.counters.odom_timeouts == 0
    r.set_param("VFO_ODOM_TMO", 0.05)  # below three periods: the floor stays
    assert r.svc._odom_tmo == pytest.approx(3.0 / r.svc.fw.rates.wall_hz)


def test_after_mission_complete_the_pose_is_held_closed_loop():
    """Issue 14: with the service's defaults the final stage settles before "Mission
    complete" and then keeps regulating: a rover pushed off the final pose is brought back."""
    r = Rig(profile=None)
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    driving(r, 1)
    r.tick_until(lambda: r.svc.mission_done, max_ticks=3000)
    assert any(t.startswith("Mission complete") for t in r.texts())
    p = r.sim.plant
    th = r.svc.route.plan.theta_rad[-1]
    p.x -= 0.03 * math.cos(th)  # pushed 3 cm back along its final heading, and turned
    p.y -= 0.03 * math.sin(th)
    p.theta += 0.05
    n = len(r.fw_got)
    r.tick(150)
    sp = r.setpoints(n)
    assert any(abs(m.vx) > 1e-3 for m in sp) and any(abs(m.yaw_rate) > 1e-3 for m in sp)
    last = r.svc.route.plan.waypoints[-1]
    assert math.hypot(p.x - last.x_m, p.y - last.y_m) < 0.01
    assert abs(p.theta - r.svc.route.plan.theta_rad[-1]) < 0.01
    assert r.svc.mission_done  # still complete: holding is not driving again


def test_paper_setting_still_stops_open_loop_after_completion():
    r = Rig(profile=0)
    for name, value in (("VFO_SETTLE_T", 0.0), ("VFO_WMAX", 0.0), ("VFO_REVERSE", 1)):
        assert r.svc.params.set(name, value)[0]
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    driving(r, 1)
    r.tick_until(lambda: r.svc.mission_done, max_ticks=3000)
    n = len(r.fw_got)
    r.tick(20)
    assert all(m.vx == 0.0 and m.yaw_rate == 0.0 for m in r.setpoints(n))


def test_an_autopilot_that_talks_only_after_the_link_opened_gets_its_parameters_listed():
    """A serial link opens while the autopilot still boots: silent when asked, it is taken to
    have no parameters; at its first heartbeat it is asked again, its list is fetched and the
    station that had the VFO-only list gets the merged one."""
    fw_params = [("SCHED_LOOP_RATE", 50.0), ("GUID_TIMEOUT", 3.0), ("BATT_MONITOR", 4.0)]
    asks: list[str] = []

    def autopilot(m: Any) -> list[Any] | None:
        if m.get_type() != "PARAM_REQUEST_LIST":
            return None
        asks.append(m.get_type())
        return [mav.MAVLink_param_value_message(n.encode(), v, mav.MAV_PARAM_TYPE_REAL32,
                                                len(fw_params), i)
                for i, (n, v) in enumerate(fw_params)]

    r = Rig()
    r.silent = True
    r.veh.inbox.clear()  # not even its start-up messages
    r.intercept = autopilot
    r.tick(300)  # 3 s of silence: taken to have no parameters
    vfo = len(r.svc.params)
    mark = len(r.got)
    r.send(mav.MAVLink_param_request_list_message(1, 1))
    r.tick(5)
    first = r.msgs("PARAM_VALUE", mark)
    assert len(first) == vfo and {m.param_count for m in first} == {vfo}
    n_asks = len(asks)
    assert n_asks >= 3  # asked at link-up and again while nothing was heard
    r.silent = False  # it has booted: heartbeats, and answers
    mark = len(r.got)
    r.tick(300)
    assert len(asks) > n_asks  # its first heartbeat brought one more request
    listed = [m for m in r.msgs("PARAM_VALUE", mark) if m.param_count == vfo + 3]
    assert sorted(m.param_index for m in listed) == list(range(vfo + 3))
    assert {"SCHED_LOOP_RATE", "GUID_TIMEOUT", "BATT_MONITOR"} <= {m.param_id for m in listed}
