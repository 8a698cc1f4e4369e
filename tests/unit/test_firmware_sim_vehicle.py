"""firmware_sim without sockets: Vehicle fed decoded messages, plants, sensor, schedule, geo."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from firmware_sim.streams import Streams
from firmware_sim.vehicle import Vehicle, VehicleConfig
from vfo_rt.core.geo import latlon_to_ned, ned_to_latlon
from vfo_rt.core.plant import DiffDriveParams, DiffDrivePlant, IdealPlant
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.core.unicycle import step_exact

GCS = (255, 190)
MASK = 0x05E7
BODY = mav.MAV_FRAME_BODY_NED


def decoded(msg):
    """Pack as a GCS would and parse back, so the vehicle sees what a link delivers."""
    enc = mav.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    return mav.MAVLink(None).parse_buffer(msg.pack(enc))[0]


def feed(v: Vehicle, msg) -> list:
    out = v.handle(decoded(msg))
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    for m in out:
        m.pack(enc)  # everything the vehicle emits must encode
    return out


def of_type(msgs, name):
    return [m for m in msgs if m.get_type() == name]


def cmd(command, p1=0.0, p2=0.0, target=1):
    return mav.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)


def ack_result(out, command):
    (ack,) = [m for m in of_type(out, "COMMAND_ACK") if m.command == command]
    assert (ack.target_system, ack.target_component) == GCS
    return ack.result


def setpoint(vx, yaw_rate, t_ms=0, mask=MASK, frame=BODY, vy=0.0, target=1):
    return mav.MAVLink_set_position_target_local_ned_message(
        t_ms, target, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, 0, yaw_rate
    )


def run(v: Vehicle, seconds: float, dt_ms: int = 10) -> list:
    out = []
    for _ in range(round(seconds * 1000 / dt_ms)):
        out += v.step(dt_ms)
    return out


@pytest.fixture
def v() -> Vehicle:
    veh = Vehicle(VehicleConfig(), IdealPlant())
    veh.start()
    return veh


def arm_guided(v: Vehicle) -> None:
    assert ack_result(feed(v, cmd(400, 1)), 400) == mav.MAV_RESULT_ACCEPTED
    out = feed(v, cmd(176, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15))
    assert ack_result(out, 176) == mav.MAV_RESULT_ACCEPTED


def test_heartbeat_reflects_mode_and_arming():
    veh = Vehicle(VehicleConfig(), IdealPlant())
    (hb,) = of_type(veh.start(), "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == 4 and hb.system_status == mav.MAV_STATE_STANDBY
    assert hb.base_mode == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    arm_guided(veh)
    (hb,) = of_type(run(veh, 1.0), "HEARTBEAT")
    assert hb.custom_mode == 15 and hb.system_status == mav.MAV_STATE_ACTIVE
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_arm_disarm_acks(v):
    assert ack_result(feed(v, cmd(400, 1)), 400) == mav.MAV_RESULT_ACCEPTED and v.armed
    assert ack_result(feed(v, cmd(400, 0.5)), 400) == mav.MAV_RESULT_DENIED and v.armed
    assert ack_result(feed(v, cmd(400, 0)), 400) == mav.MAV_RESULT_ACCEPTED and not v.armed
    ci = mav.MAVLink_command_int_message(1, 1, 0, 400, 0, 0, 1, 0, 0, 0, 0, 0, 0)
    assert ack_result(feed(v, ci), 400) == mav.MAV_RESULT_ACCEPTED and v.armed


def test_arming_needs_an_estimate_unless_forced():
    veh = Vehicle(VehicleConfig(), IdealPlant(), OdometrySensor(SensorParams(delay_samples=3)))
    veh.start()
    assert ack_result(feed(veh, cmd(400, 1)), 400) == mav.MAV_RESULT_FAILED
    assert ack_result(feed(veh, cmd(400, 1, 21196)), 400) == mav.MAV_RESULT_ACCEPTED


def test_mode_changes(v):
    flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert ack_result(feed(v, cmd(176, flag, 15)), 176) == mav.MAV_RESULT_ACCEPTED
    assert v.mode == 15
    assert ack_result(feed(v, cmd(176, flag, 10)), 176) == mav.MAV_RESULT_DENIED  # AUTO
    assert ack_result(feed(v, cmd(176, 0, 4)), 176) == mav.MAV_RESULT_DENIED  # no custom flag
    assert v.mode == 15
    out = feed(v, mav.MAVLink_set_mode_message(1, flag, 0))
    assert ack_result(out, mav.MAVLINK_MSG_ID_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    assert v.mode == 0


def test_unknown_command_unsupported_and_other_targets_ignored(v):
    assert ack_result(feed(v, cmd(mav.MAV_CMD_DO_SET_HOME)), 179) == mav.MAV_RESULT_UNSUPPORTED
    assert feed(v, cmd(400, 1, target=7)) == [] and not v.armed
    assert ack_result(feed(v, cmd(400, 1, target=0)), 400) == mav.MAV_RESULT_ACCEPTED


def test_setpoints_ignored_when_disarmed_or_in_hold(v):
    feed(v, setpoint(1.0, 0.5))
    run(v, 0.5)
    feed(v, cmd(400, 1))  # armed but still HOLD
    feed(v, setpoint(1.0, 0.5))
    run(v, 0.5)
    assert (v.plant.x, v.plant.y, v.plant.theta) == (0.0, 0.0, 0.0)
    assert v.ignored_setpoints == 2


def test_guided_follows_the_exact_arc(v):
    arm_guided(v)
    feed(v, setpoint(1.0, 0.5))
    run(v, 2.0)
    th, x, y = step_exact(0.0, 0.0, 0.0, 0.5, 1.0, 2.0)
    assert v.plant.theta == pytest.approx(th) and v.plant.x == pytest.approx(x)
    assert v.plant.y == pytest.approx(y)
    feed(v, setpoint(-1.0, 0.0))  # backward
    x0, y0, th0 = v.plant.x, v.plant.y, v.plant.theta
    run(v, 1.0)
    assert v.plant.x - x0 == pytest.approx(-math.cos(th0))
    assert v.plant.y - y0 == pytest.approx(-math.sin(th0))


def test_guided_timeout_stops_with_statustext(v):
    arm_guided(v)
    feed(v, setpoint(1.0, 0.0))
    out = run(v, 2.9)
    assert not of_type(out, "STATUSTEXT") and v.command == (0.0, 1.0)
    out = run(v, 0.2)
    assert any(b"timeout" in m.text.encode() for m in of_type(out, "STATUSTEXT"))
    x = v.plant.x
    assert x == pytest.approx(3.01, abs=0.011)
    run(v, 1.0)
    assert v.plant.x == x and v.command == (0.0, 0.0)


def test_bad_mask_frame_and_nan_give_rate_limited_statustext(v):
    arm_guided(v)
    out = feed(v, setpoint(1.0, 0.0, mask=0x0DFC))  # position only
    assert len(of_type(out, "STATUSTEXT")) == 1 and v.setpoint is None
    assert feed(v, setpoint(1.0, 0.0, mask=0x0DFC)) == []  # within the rate limit
    run(v, 5.0)
    assert len(of_type(feed(v, setpoint(1.0, 0.0, mask=0)), "STATUSTEXT")) == 1
    assert of_type(feed(v, setpoint(1.0, 0.0, frame=mav.MAV_FRAME_LOCAL_NED)), "STATUSTEXT")
    assert of_type(feed(v, setpoint(float("nan"), 0.0)), "STATUSTEXT")
    assert feed(v, setpoint(1.0, float("inf"))) == []  # same complaint: rate-limited
    assert v.setpoint is None
    for frame in (mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED):
        feed(v, setpoint(0.3, 0.1, frame=frame))
        assert v.setpoint == pytest.approx((0.1, 0.3))  # float32 on the wire


def test_message_interval_request_message_and_data_streams(v):
    out = feed(v, cmd(511, 331, 10000))
    assert ack_result(out, 511) == mav.MAV_RESULT_ACCEPTED and v.odometry_period_ms == 10
    out = run(v, 1.0)
    assert len(of_type(out, "ODOMETRY")) == 100 and len(of_type(out, "ATTITUDE")) == 10
    assert ack_result(feed(v, cmd(511, 30, -1)), 511) == mav.MAV_RESULT_ACCEPTED
    assert ack_result(feed(v, cmd(511, 9999, 1000)), 511) == mav.MAV_RESULT_DENIED
    assert not of_type(run(v, 1.0), "ATTITUDE")
    assert ack_result(feed(v, cmd(511, 30, 0)), 511) == mav.MAV_RESULT_ACCEPTED
    assert len(of_type(run(v, 1.0), "ATTITUDE")) == 10
    feed(v, mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_POSITION, 20, 1))
    out = run(v, 1.0)
    assert len(of_type(out, "LOCAL_POSITION_NED")) == 20
    assert len(of_type(out, "GLOBAL_POSITION_INT")) == 20
    for msg_id, name in (
        (242, "HOME_POSITION"),
        (49, "GPS_GLOBAL_ORIGIN"),
        (0, "HEARTBEAT"),
        (148, "AUTOPILOT_VERSION"),
        (331, "ODOMETRY"),
        (1, "SYS_STATUS"),
    ):
        out = feed(v, cmd(512, msg_id))
        assert ack_result(out, 512) == mav.MAV_RESULT_ACCEPTED and of_type(out, name)
    assert ack_result(feed(v, cmd(512, 12345)), 512) == mav.MAV_RESULT_DENIED
    out = feed(v, cmd(520, 1))
    assert ack_result(out, 520) == mav.MAV_RESULT_ACCEPTED
    (ver,) = of_type(out, "AUTOPILOT_VERSION")
    assert ver.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED


def test_pose_messages_share_the_sample_stamp_and_agree():
    veh = Vehicle(VehicleConfig(), IdealPlant(theta=3.0, x=1.0, y=-2.0))
    veh.start()
    arm_guided(veh)
    feed(veh, setpoint(1.0, 1.0))
    out = run(veh, 1.0)
    (odo,) = [m for m in of_type(out, "ODOMETRY") if m.time_usec == 1_000_000]
    (lpn,) = [m for m in of_type(out, "LOCAL_POSITION_NED") if m.time_boot_ms == 1000]
    (att,) = [m for m in of_type(out, "ATTITUDE") if m.time_boot_ms == 1000]
    (gpi,) = [m for m in of_type(out, "GLOBAL_POSITION_INT") if m.time_boot_ms == 1000]
    assert (odo.frame_id, odo.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD)
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])
    assert (odo.x, odo.y) == pytest.approx((lpn.x, lpn.y))
    yaw = 2.0 * math.atan2(odo.q[3], odo.q[0])
    assert -math.pi < att.yaw <= math.pi and att.yaw == pytest.approx(4.0 - 2.0 * math.pi)
    assert math.cos(yaw - att.yaw) == pytest.approx(1.0)
    assert odo.vx == pytest.approx(1.0) and odo.yawspeed == pytest.approx(1.0)
    assert gpi.hdg == round(math.degrees(4.0) * 100) and 0 <= gpi.hdg < 36000
    lat, lon = ned_to_latlon(odo.x, odo.y, veh.cfg.home.lat_deg, veh.cfg.home.lon_deg)
    assert (gpi.lat, gpi.lon) == (round(lat * 1e7), round(lon * 1e7))


def test_lockstep_awaiting_is_released_by_matching_stamp(v):
    assert v.awaiting_ms == 0
    feed(v, setpoint(0.0, 0.0, t_ms=5))
    assert v.awaiting_ms == 0
    feed(v, setpoint(0.0, 0.0, t_ms=0))  # disarmed: ignored, but it still answers the sample
    assert v.awaiting_ms is None
    v.step(v.odometry_period_ms)
    assert v.awaiting_ms == 20


def test_ideal_plant_is_step_exact():
    p = IdealPlant(0.3, 1.0, 2.0)
    assert p.step(0.7, 1.5, 0.01) == (0.7, 1.5)
    assert (p.theta, p.x, p.y) == step_exact(0.3, 1.0, 2.0, 0.7, 1.5, 0.01)


@pytest.mark.parametrize("saturation", ["scale", "clip"])
def test_diffdrive_respects_wheel_limits_lag_and_accel(saturation):
    p = DiffDrivePlant(DiffDriveParams(0.5, 0.1, 10.0, 0.1, 50.0, saturation))
    prev = (0.0, 0.0)
    for _ in range(300):
        p.step(3.0, 5.0, 0.01)  # asks for wheels of 57.5 and 42.5 rad/s
        assert abs(p.left) <= 10.0 and abs(p.right) <= 10.0
        assert abs(p.left - prev[0]) <= 0.5 + 1e-12 and abs(p.right - prev[1]) <= 0.5 + 1e-12
        prev = (p.left, p.right)
    assert p.left == pytest.approx(10.0)
    if saturation == "scale":  # same curvature as asked, at the top speed it allows
        assert p.right == pytest.approx(10.0 * 42.5 / 57.5) and p.u1 / p.u2 == pytest.approx(0.6)
    else:  # both clipped: the turn is lost
        assert p.right == pytest.approx(10.0) and p.u1 == pytest.approx(0.0, abs=1e-9)
    p.step(2.0, 0.0, 10.0)  # long step: lag settled; spin in place to the right
    assert p.left == pytest.approx(5.0) and p.right == pytest.approx(-5.0)
    assert p.u1 == pytest.approx(2.0) and p.u2 == pytest.approx(0.0, abs=1e-9)


def test_sensor_seeded_delay_and_drop():
    def samples(params):
        s = OdometrySensor(params)
        return [s.sample(t, 0.0, float(t), 0.0, 1.0, 0.0) for t in range(0, 200, 10)]

    noisy = SensorParams(noise_pos_m=0.1, noise_yaw_rad=0.1, drop_prob=0.3, seed=4)
    a, b = samples(noisy), samples(noisy)
    assert a == b and None in a and any(s is not None and s.x != s.t_ms for s in a)
    delayed = samples(SensorParams(delay_samples=2))
    assert delayed[:2] == [None, None] and delayed[2].t_ms == 0 and delayed[2].x == 0.0


def test_streams_keep_average_rate_on_coarse_ticks():
    st = Streams()
    st.set_interval_us(331, 5000, 0)
    n = sum(331 in st.due(t) for t in range(2, 1002, 2))
    assert n == 200


def test_geo_round_trip_and_scale():
    lat0, lon0 = -35.363261, 149.16523
    lat, lon = ned_to_latlon(100.0, -50.0, lat0, lon0)
    assert latlon_to_ned(lat, lon, lat0, lon0) == pytest.approx((100.0, -50.0), abs=1e-9)
    assert (lat - lat0) * math.pi / 180 * 6378137.0 == pytest.approx(100.0)
    lat, lon = ned_to_latlon(0.0, 1000.0, 10.0, 179.9999)  # across the antimeridian
    assert lon < -179.99 and latlon_to_ned(lat, lon, 10.0, 179.9999)[1] == pytest.approx(1000.0)
    with pytest.raises(ValueError):
        ned_to_latlon(0.0, 0.0, 90.0, 0.0)
