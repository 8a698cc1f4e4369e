"""An upload made under way is planned in a worker thread (ServiceConfig.planning "thread",
what `vfo-rt run` does): the control ticks go on meanwhile and the ACK comes when the plan is
done. The service on fake links and a simulated clock, but a real thread and wall time (so
e2e): between ticks the loop sleeps 1 ms, as a loop waiting for its next deadline does."""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_service_unit import ACC, START, Rig, sim_a
from vfo_rt.mavlink.mission_plan import prediction_texts, prepare_mission
from vfo_rt.mavlink.modes import AUTO
from vfo_rt.mission.items import to_mission_item_int
from vfo_rt.testing.mission_set import local_mission


def long_mission():
    """20 way-points from SimA's start: a long prediction (and with the corridor, several)."""
    x0, y0 = START[1], START[2]
    pts = [(x0, y0)] + [(x0 + 1.5 * (i % 5) - 3.0, y0 + 1.2 * i) for i in range(20)]
    return local_mission(pts, 0.0)


def test_an_upload_under_way_is_planned_while_the_rover_is_driven():
    r = Rig(planning="thread")
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED  # stopped: planned at once
    r.set_param("VFO_CORRIDOR", 0.25)  # shaping: several predictions for the long mission
    assert r.arm() == ACC and r.set_mode(AUTO) == ACC
    r.tick(100)
    old = r.svc.ctl.plan
    items = long_mission()
    r.send(mav.MAVLink_mission_count_message(1, 1, len(items), 0))
    mark = len(r.got)
    sent_last = False
    for _ in range(200):  # the item exchange, one tick each
        r.tick()
        new, mark = r.got[mark:], len(r.got)
        for m in new:
            if m.get_type() == "MISSION_REQUEST_INT":
                r.send(to_mission_item_int(items[m.seq], 1, 1))
                sent_last = m.seq == len(items) - 1
        if sent_last:
            break
    assert sent_last
    fw_mark, ack, ticks = len(r.fw_got), None, 0
    deadline = time.monotonic() + 30.0
    while ack is None and time.monotonic() < deadline:
        time.sleep(0.001)
        r.tick()
        ticks += 1
        acks = [m for m in r.got[mark:] if m.get_type() == "MISSION_ACK"]
        ack = acks[0] if acks else None
        mark = len(r.got)
        if ticks == 1:  # the plan is being worked out: the old one still drives
            assert ack is None and r.svc.ctl.plan is old and r.svc.driving
            assert r.svc.missions.upload_peer is not None
    assert ack is not None and ack.type == mav.MAV_MISSION_ACCEPTED
    assert ticks > 1 and r.setpoints(fw_mark), "no tick while the upload was planned"
    assert r.svc.ctl.plan is not old and r.svc.route.plan.n == 20
    assert r.svc.route.plan.etas is not None  # shaped for the corridor, in the thread
    r.svc.close()


def _tick_until(r: Rig, cond, timeout_s: float = 30.0) -> bool:
    """Ticks with the loop's 1 ms wait between them until cond() (the worker thread works in
    wall time); False at the timeout."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
        r.tick()
    return True


def _report_of(r: Rig, items, pose, current_seq=None) -> list[str]:
    """The upload report prepare_mission's prediction makes, as the service said it before
    it answered uploads ahead of their prediction."""
    prep = prepare_mission(items, r.svc.params.snapshot(), None, pose, current_seq=current_seq)
    return prediction_texts(prep)


def test_a_stopped_upload_is_answered_before_its_prediction_and_the_report_follows():
    r = Rig(planning="thread")
    r.tick(5)
    pose = (r.svc.fw.odom.theta_rad, r.svc.fw.odom.x_m, r.svc.fw.odom.y_m)
    mark = len(r.got)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert not [t for t in r.texts(mark) if t.startswith("Mission:")]  # nothing predicted yet
    assert r.svc._prepared.prediction is None and r.svc.route.plan.n == 5
    assert _tick_until(r, lambda: any(t.startswith("Mission:") for t in r.texts(mark)))
    assert r.texts(mark) == _report_of(r, sim_a(), pose)  # the same report, a little later
    assert r.svc._prepared.prediction is not None and r.svc._prepared.route is r.svc.route
    r.svc.close()


def test_a_fence_upload_checks_the_predicted_path_of_a_mission_not_yet_predicted():
    from tests.unit.test_fence_service import TIGHT, polygon, upload_fence

    r = Rig(planning="thread")
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert r.svc._prepared.prediction is None  # its report is still to come
    # SimA's straight segments keep inside TIGHT, its predicted path does not
    ack = upload_fence(r, polygon(TIGHT))
    assert ack.type == mav.MAV_MISSION_INVALID
    assert r.svc.fence.empty
    r.svc.close()


def test_a_re_plan_under_way_says_so_at_once_and_its_figures_when_predicted():
    r = Rig(planning="thread")
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert _tick_until(r, lambda: r.svc._prepared.prediction is not None)
    assert r.arm() == ACC and r.set_mode(AUTO) == ACC
    r.tick(50)
    mark = len(r.got)
    r.set_param("WP_SPEED", 0.3)  # the tick that re-plans: no prediction in it
    assert r.texts(mark) == ["Re-planned after WP_SPEED change"]
    assert r.svc._prepared.prediction is None and r.svc.driving
    assert _tick_until(r, lambda: len(r.texts(mark)) > 1)
    texts = r.texts(mark)
    assert texts[1].startswith("max ") and " m off at WP" in texts[1], texts
    assert r.svc._prepared.prediction is not None and r.svc.driving
    r.svc.close()


def test_a_mission_restored_at_start_is_predicted_beside_the_loop_and_not_reported(tmp_path):
    """The restored plan gets its prediction (a fence uploaded later checks it without
    predicting in the loop), and nothing is said of it: no station asked for anything."""
    r = Rig(state_dir=tmp_path)
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    r.svc.close()
    r2 = Rig(state_dir=tmp_path, planning="thread")
    assert r2.svc.route.plan.n == 5 and r2.svc._prepared.prediction is None
    assert _tick_until(r2, lambda: r2.svc._prepared.prediction is not None)
    assert r2.svc._prepared.route is r2.svc.route
    r2.tick(5)
    assert not [t for t in r2.texts() if t.startswith(("Mission:", "max "))]
    r2.svc.close()
