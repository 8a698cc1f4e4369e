"""Stream negotiation in FirmwareSide, fed messages and a fake clock (no sockets).

The answers modelled are ArduPilot Rover SITL's, as measured (docs/ardupilot-notes.md): 50 Hz
denied as too fast at SCHED_LOOP_RATE 50, 40 Hz accepted, ODOMETRY denied with "No ap_message".
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mavlink import pose_streams as st
from vfo_rt.mavlink.firmware_side import EV_STREAMS, FirmwareSide

FW = mav.MAVLink(None, srcSystem=1, srcComponent=1)
ODO, LPN, ATT, GPI = 331, 32, 30, 33
SMI = mav.MAV_CMD_SET_MESSAGE_INTERVAL


def rx(msg: Any) -> Any:
    return mav.MAVLink(None).parse_buffer(bytes(msg.pack(FW)))[0]


def heartbeat(autopilot: int = mav.MAV_AUTOPILOT_ARDUPILOTMEGA) -> Any:
    return rx(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GROUND_ROVER, autopilot, 1, 0, 4, 3))


def ack(result: int, cmd: int = SMI, target: int = 1) -> Any:
    return rx(mav.MAVLink_command_ack_message(cmd, result, 0, 0, target, 191))


def text(s: str) -> Any:
    return rx(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, s.encode()))


def param(name: str, value: float) -> Any:
    return rx(mav.MAVLink_param_value_message(name.encode(), value, 4, 1240, 65535))


def intervals(out: list[Any]) -> list[tuple[int, float]]:
    return [(int(m.param1), m.param2) for m in out
            if m.get_type() == "COMMAND_LONG" and m.command == SMI]


class ArduPilotLike:
    """Answers SET_MESSAGE_INTERVAL as ArduPilot Rover does at SCHED_LOOP_RATE `loop_hz`."""

    def __init__(self, fw: FirmwareSide, loop_hz: float = 50, answers_param: bool = True):
        self.fw, self.loop_hz, self.answers_param = fw, loop_hz, answers_param
        self.granted: dict[int, float] = {}
        self.sent: list[Any] = []

    def feed(self, out: list[Any], now_s: float) -> None:
        self.sent += out
        for m in out:
            if m.get_type() == "PARAM_REQUEST_READ" and self.answers_param:
                self.fw.handle(param("SCHED_LOOP_RATE", self.loop_hz), now_s)
            if m.get_type() != "COMMAND_LONG":
                continue
            if m.command != SMI:
                self.fw.handle(ack(mav.MAV_RESULT_ACCEPTED, m.command), now_s)
                continue
            msg_id, us = int(m.param1), m.param2
            if msg_id == ODO:
                self.fw.handle(text("No ap_message for mavlink id (331)"), now_s)
                self.fw.handle(ack(mav.MAV_RESULT_DENIED), now_s)
            elif us > 0 and int(us // 1000) * 800 < int(1e6 / self.loop_hz):
                self.fw.handle(text(f"Requested rate for message ID {msg_id} too fast. Increas"), now_s)
                self.fw.handle(ack(mav.MAV_RESULT_DENIED), now_s)
            else:
                self.granted[msg_id] = us
                self.fw.handle(ack(mav.MAV_RESULT_ACCEPTED), now_s)

    def samples(self, fw: FirmwareSide, t0_s: float, dur_s: float, hz: float, speedup: float) -> float:
        """LPN + ATTITUDE pairs at `hz` firmware time; the wall clock runs 1/speedup as fast."""
        n = int(dur_s * speedup * hz)
        for k in range(n):
            t_ms = int(1000 * (t0_s * speedup) + k * 1000 / hz)
            wall = t0_s + k / (hz * speedup)
            fw.handle(rx(mav.MAVLink_local_position_ned_message(t_ms, 1.0, 2.0, 0, 0, 0, 0)), wall)
            fw.handle(rx(mav.MAVLink_attitude_message(t_ms, 0, 0, 0.5, 0, 0, 0)), wall)
        return t0_s + dur_s


def negotiate(loop_hz: float = 50, answers_param: bool = True) -> tuple[FirmwareSide, ArduPilotLike, float]:
    fw = FirmwareSide(1)
    ap = ArduPilotLike(fw, loop_hz, answers_param)
    fw.handle(heartbeat(), 0.0)
    ap.feed(fw.stream_requests(50.0), 0.0)
    t = 0.0
    for _ in range(20):  # upkeep runs at 2 Hz
        t += 0.5
        ap.feed(fw.upkeep(t), t)
    return fw, ap, t


def test_ardupilot_denial_falls_back_to_the_scheduler_floor():
    fw, ap, _ = negotiate()
    assert ap.granted[LPN] == 25000 and ap.granted[ATT] == 25000  # 40 Hz at SCHED_LOOP_RATE 50
    assert fw.streams.state(ODO) == st.GONE
    asked = intervals(ap.sent)
    # 50 Hz once, 40 Hz once per pose stream; ODOMETRY asked once; no repeats after that
    assert asked.count((LPN, 20000)) == 1 and asked.count((LPN, 25000)) == 1
    assert asked.count((ODO, 20000)) == 1 and [i for i, _ in asked].count(ODO) == 1
    assert sum(m.get_type() == "PARAM_REQUEST_READ" for m in ap.sent) == 1


def test_no_request_storm_while_the_service_keeps_asking():
    fw, ap, t = negotiate()
    mark = len(ap.sent)
    for _ in range(200):  # samples flow, yet the service asks on every upkeep (odometry
        t = ap.samples(fw, t, 0.5, 40, 1)  # timeout shorter than the sample gaps)
        ap.feed(fw.stream_requests(50.0) + fw.upkeep(t), t)
    assert intervals(ap.sent[mark:]) == []


def test_without_samples_renegotiation_backs_off():
    fw = FirmwareSide(1)
    ap = ArduPilotLike(fw)
    fw.handle(heartbeat(), 0.0)
    t = 0.0
    starts = []
    while t < 100:
        out = fw.stream_requests(50.0) + fw.upkeep(t)
        if any(i == ODO for i, _ in intervals(out)):
            starts.append(t)
        ap.feed(out, t)
        t += 0.5
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert gaps == sorted(gaps) and gaps[-1] >= 30 and len(starts) <= 9
    assert len(intervals(ap.sent)) < 60  # the old behaviour: 5 requests a second, ~1000 here


def test_rate_measured_and_the_operator_told_what_to_change():
    fw, ap, t = negotiate()
    fw.events.clear()
    fw.stream_texts.clear()
    ap.samples(fw, t, 3.0, 40, 10)
    assert fw.rates is not None
    assert abs(fw.rates.boot_hz - 40) < 0.5 and abs(fw.rates.wall_hz - 400) < 5
    assert abs(fw.rates.speedup - 10) < 0.2
    assert fw.stream_texts == ["Pose 40 Hz via LPN+ATTITUDE (want 50)",
                              "More: SCHED_LOOP_RATE>=63 (now 50), reboot"]
    assert all(len("fw: " + s) <= 50 for s in fw.stream_texts)
    assert fw.events.count(EV_STREAMS) == 1
    assert abs(fw.min_odometry_timeout_s() - 3 / 400) < 1e-3


def test_no_loop_rate_answer_falls_back_by_doubling():
    fw, ap, _ = negotiate(answers_param=False)
    assert ap.granted[LPN] == 40000  # 25 Hz: 20 ms doubled once is already accepted
    assert sum(m.get_type() == "PARAM_REQUEST_READ" for m in ap.sent) == st.PARAM_TRIES


def test_unanswered_requests_are_resent_with_back_off_then_dropped():
    fw = FirmwareSide(1)
    sends: list[float] = []
    t = 0.0
    out = fw.stream_requests(50.0, t)
    while t < 10:  # upkeep only: one negotiation, nobody answers
        sends += [t for i, _ in intervals(out) if i == LPN]
        t += 0.5
        out = fw.upkeep(t)
    assert len(sends) == st.MAX_TRIES
    assert [b - a for a, b in zip(sends, sends[1:])] == [1.0, 2.0]
    assert fw.streams.state(LPN) == st.GONE and fw.streams.settled


def test_vfo_sim_grant_is_unchanged():
    fw = FirmwareSide(1)
    fw.handle(heartbeat(), 0.0)
    out = fw.stream_requests(50.0, 0.0)
    assert set(intervals(out)) == {(ODO, 20000), (LPN, 20000), (ATT, 20000), (GPI, 200000)}
    assert any(m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_REQUEST_MESSAGE
               for m in out)
    for _ in intervals(out):
        fw.handle(ack(mav.MAV_RESULT_ACCEPTED), 0.01)
    assert fw.streams.settled and fw.streams.state(ODO) == st.OK
    slow = fw.slow_pose_streams()
    assert intervals(slow) == [(LPN, 0), (ATT, 0)]


def test_acks_for_someone_else_are_not_ours():
    fw = FirmwareSide(1)
    fw.stream_requests(50.0, 0.0)
    fw.handle(ack(mav.MAV_RESULT_DENIED, target=250), 0.01)
    assert fw.streams.state(ODO) == st.WAIT


def test_reboot_renegotiates_at_upkeep():
    fw, ap, t = negotiate()
    t = ap.samples(fw, t, 2.5, 40, 10)
    mark = len(ap.sent)
    fw.handle(rx(mav.MAVLink_local_position_ned_message(5, 0, 0, 0, 0, 0, 0)), t)
    fw.handle(rx(mav.MAVLink_attitude_message(5, 0, 0, 0, 0, 0, 0)), t)
    assert "restarted" in fw.events
    ap.feed(fw.upkeep(t + 0.5), t + 0.5)
    assert (ODO, 20000) in intervals(ap.sent[mark:])


def test_ardupilot_floor_rule():
    assert st.ardupilot_min_interval_us(50) == 25000
    assert st.ardupilot_min_interval_us(400) == 4000  # 2500 us / 800 -> 3.125 -> 4 ms
    assert st.loop_rate_for_interval(20000) == 63
    assert st.loop_rate_for_interval(25000) == 50


def test_origin_asked_again_with_back_off_until_known():
    fw = FirmwareSide(1)
    ap = ArduPilotLike(fw)
    fw.handle(heartbeat(), 0.0)
    asks: list[float] = []
    t = 0.0
    out = fw.stream_requests(50.0, t)
    while t < 40:
        asks += [t for m in out if m.get_type() == "COMMAND_LONG"
                 and m.command == mav.MAV_CMD_REQUEST_MESSAGE]
        ap.feed(out, t)  # accepted, but no GPS_GLOBAL_ORIGIN follows (EKF origin not set)
        t = ap.samples(fw, t, 0.5, 40, 1)  # samples flow: no renegotiation
        out = fw.upkeep(t)
    gaps = [b - a for a, b in zip(asks, asks[1:])]
    assert gaps == sorted(gaps) and len(asks) <= 7 and gaps[-1] >= 8
    fw.handle(rx(mav.MAVLink_gps_global_origin_message(-353632610, 1491652300, 584000)), t)
    later = [m for k in range(120) for m in fw.upkeep(t + 0.5 * k)
             if m.get_type() == "COMMAND_LONG" and m.command == mav.MAV_CMD_REQUEST_MESSAGE]
    assert later == []


def test_samples_from_before_the_grant_do_not_count():
    fw = FirmwareSide(1)
    ap = ArduPilotLike(fw)
    fw.handle(heartbeat(), 0.0)
    out = fw.stream_requests(50.0, 0.0)  # answers held back: the default 1 Hz flows first
    t = ap.samples(fw, 0.0, 3.0, 1, 10)
    ap.feed(out, t)
    for _ in range(4):
        t += 0.5
        ap.feed(fw.upkeep(t), t)
    assert fw.streams.settled
    fw.stream_texts.clear()
    ap.samples(fw, t, 2.5, 40, 10)
    assert fw.rates is not None and abs(fw.rates.boot_hz - 40) < 0.5
    assert fw.stream_texts[0] == "Pose 40 Hz via LPN+ATTITUDE (want 50)"  # the first announced


def test_the_rate_measured_stands_through_a_reboot_until_a_new_window_is_full():
    neg = st.StreamNegotiator(1, 1)
    for k in range(100):  # 5 s at 20 Hz of firmware time, 40 Hz of wall time; nobody asks
        neg.on_sample(k * 0.025, 1000 + k * 50)
    for k in range(60):  # the firmware restarts: its clock starts again, now at 10 Hz
        neg.on_sample(3.0 + k * 0.05, k * 100)
        r = neg.rates
        assert r is not None
        if k < 40:  # under MEASURE_S of the new time base: the old figure stands
            assert abs(r.boot_hz - 20) < 0.5 and abs(r.speedup - 2) < 0.05
    assert abs(r.boot_hz - 10) < 0.5 and abs(r.speedup - 2) < 0.05
