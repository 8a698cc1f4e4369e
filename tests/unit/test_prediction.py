"""The predicted path (core.prediction), corridor shaping and eta choice (core.corridor),
the one pipeline (mavlink.mission_plan) and the service's upload report and refusals."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.unit.test_service_unit import ACC, Rig, sim_a
from vfo_rt.core.planner import Waypoint, plan
from vfo_rt.core.prediction import polyline_deviation, predict
from vfo_rt.core.vfo import ControllerConfig
from vfo_rt.mavlink.mission_plan import predict_prepared, prepare_mission
from vfo_rt.mavlink.modes import AUTO
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.mission.route import RouteError
from vfo_rt.testing.mission_set import square_mission, zigzag_mission


def values(**kw: float) -> dict:
    v = ParamStore().snapshot()
    v["VFO_WMAX"] = 2.0
    v.update(kw)
    return v


def test_polyline_deviation_by_hand():
    px, py = [0.0, 2.0, 2.0], [0.0, 0.0, 2.0]  # east 2 m, then north 2 m (x, y as given)
    xs = [1.0, 3.0, 1.0, 2.0]
    ys = [1.0, 3.0, -0.5, 1.0]
    # (1,1): 1 from both segments; (3,3): sqrt(2) from the end (2,2); (1,-0.5): 0.5; (2,1): 0
    d, k = polyline_deviation(xs, ys, px, py)
    assert k == 1 and d == pytest.approx(math.sqrt(2.0))
    d, k = polyline_deviation([1.0, 1.0], [1.0, -0.5], px, py)
    assert (d, k) == (pytest.approx(1.0), 0)
    assert polyline_deviation([2.0], [1.0], px, py) == (0.0, 0)
    assert polyline_deviation([], [], px, py) == (0.0, -1)
    assert polyline_deviation([3.0], [4.0], [0.0], [0.0]) == (pytest.approx(5.0), 0)


def test_straight_segment_prediction():
    p = plan([Waypoint(3.0, 0.0, eps_m=0.01)], 0.0, 5.0, 3.5, start_xy=(0.0, 0.0))
    pr = predict(p, ControllerConfig(), (0.0, 0.0, 0.0), 50.0)
    assert pr.complete and pr.all_within_eps
    assert pr.max_dev_m < 1e-9  # on the line all along
    assert pr.polyline_length_m == pytest.approx(3.0)
    assert 2.98 < pr.path_length_m <= 3.0 + 1e-9
    assert pr.max_abs_u1_radps < 1e-9
    assert 3.0 / 0.4 < pr.duration_s < 60.0  # the paper's profile slows down exponentially
    assert pr.path_x_m[0] == 0.0 and pr.path_x_m[-1] == pytest.approx(3.0, abs=0.01)


def test_a_corner_is_measured_where_it_bows_out():
    p = plan([Waypoint(3.0, 0.0), Waypoint(3.0, 3.0)], math.pi / 2, 5.0, 3.5, (0.0, 0.0))
    pr = predict(p, ControllerConfig(), (0.0, 0.0, 0.0), 50.0)
    assert pr.max_dev_m > 0.2  # VFO's default eta bows out
    d, _ = polyline_deviation(pr.path_x_m, pr.path_y_m, [0, 3, 3], [0, 0, 3])
    assert d == pytest.approx(pr.max_dev_m, abs=0.01)
    assert pr.max_dev_segment in (1, 2) and pr.path_length_m > pr.polyline_length_m


def test_per_segment_eta_equal_to_the_global_one_is_the_same_plan():
    wps = [Waypoint(2.0, 0.0), Waypoint(2.0, 2.0), Waypoint(0.0, 3.0)]
    a = plan(wps, 1.0, 5.0, 3.5, (0.0, 0.0))
    b = plan(wps, 1.0, 5.0, 3.5, (0.0, 0.0), etas=[3.5, 3.5, 3.5])
    assert a.theta_rad == b.theta_rad and a.t_hat_s == b.t_hat_s
    assert predict(a, ControllerConfig()).path_x_m == predict(b, ControllerConfig()).path_x_m


def test_corridor_keeps_the_square_inside():
    items = square_mission()
    off = prepare_mission(items, values(), None, None)
    assert off.prediction is not None and off.prediction.max_dev_m > 0.5  # 0.88 m measured
    on = prepare_mission(items, values(VFO_CORRIDOR=0.25), None, None)
    pr = on.prediction
    assert pr is not None and pr.max_dev_m <= 0.25 and pr.complete and pr.all_within_eps
    assert on.route.plan is not None and on.route.plan.etas is not None
    # the same way-points (no auxiliary ones), each passed
    assert on.route.plan.waypoints == off.route.plan.waypoints
    assert pr.duration_s <= 1.15 * off.prediction.duration_s
    assert any("corridor 0.25 m" in n for n in on.notes)


def test_an_infeasible_corridor_is_refused_with_the_deviation_named():
    with pytest.raises(RouteError) as e:
        prepare_mission(zigzag_mission(), values(VFO_CORRIDOR=0.001), None, None)
    assert "corridor 0.001 m cannot be kept: predicted " in e.value.refusal
    assert " m off near WP" in e.value.refusal


def test_auto_eta_gives_a_shorter_path_where_it_matters():
    items = square_mission()
    default = prepare_mission(items, values(), None, None).prediction
    auto = prepare_mission(items, values(VFO_AUTO_ETA=1), None, None)
    assert default is not None and auto.prediction is not None
    assert auto.prediction.path_length_m <= 0.97 * default.path_length_m
    assert auto.prediction.complete and auto.prediction.all_within_eps
    assert any("auto" in n for n in auto.notes)


# ---- the service, sans-IO --------------------------------------------------------------------


def test_upload_reports_the_prediction():
    r = Rig()
    r.tick(5)
    mark = len(r.got)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    texts = r.texts(mark)
    assert texts[0].startswith("Mission: 5 WP, predicted ") and " path " in texts[0]
    assert texts[1].startswith("max ") and " m off at WP" in texts[1] and "rad/s" in texts[1]
    assert all(len(t) <= 50 for t in texts)
    pr = r.svc._prepared.prediction
    assert pr.path_x_m[0] == pytest.approx(-4.0) and pr.path_y_m[0] == pytest.approx(3.5)


def test_infeasible_corridor_upload_is_refused_and_the_old_mission_kept():
    r = Rig()
    r.tick(5)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    old = r.svc.route
    mark = len(r.got)
    r.set_param("VFO_CORRIDOR", 0.001)  # a re-plan of the active mission fails: it stays
    assert r.svc.route is old
    assert any(t.startswith("Re-plan failed: corridor 0.001 m cannot be kept")
               for t in r.texts(mark))
    mark = len(r.got)
    ack = r.upload(zigzag_mission())
    assert ack.type != mav.MAV_MISSION_ACCEPTED
    said = "".join(r.texts(mark))  # long texts come in 50-char chunks
    assert "Mission rejected: corridor 0.001 m cannot be kept: predicted" in said
    assert r.svc.route is old and len(r.svc.missions.mission) == len(sim_a())


def test_with_the_corridor_only_user_items_are_reached_or_current():
    r = Rig()
    r.tick(5)
    r.set_param("VFO_CORRIDOR", 0.25)
    r.set_param("VFO_AUTO_ETA", 1)
    mark = len(r.got)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    assert r.svc.route.plan.etas is not None  # shaped
    assert r.arm() == ACC and r.set_mode(AUTO) == ACC
    r.tick_until(lambda: r.svc.mission_done, max_ticks=4000)
    user = {w.seq for w in r.svc.route.plan.waypoints}
    assert user == {1, 2, 3, 4, 5}
    reached = [m.seq for m in r.msgs("MISSION_ITEM_REACHED", mark)]
    assert reached == [1, 2, 3, 4, 5]
    assert {m.seq for m in r.msgs("MISSION_CURRENT", mark)} <= user


# ---- vfo-rt plan ------------------------------------------------------------------------------


def _plan_cli(capsys, *args: str) -> tuple[int, str, str]:
    from vfo_rt.cli import main

    rc = main(["plan", *args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_plan_reports_the_prediction_and_the_corridor(capsys, tmp_path):
    import json

    from vfo_rt.mission.files import write_mission_file

    f = tmp_path / "square.waypoints"
    write_mission_file(f, square_mission())
    rc, out, _ = _plan_cli(capsys, str(f), "--json", "--param", "VFO_WMAX=2")
    assert rc == 0
    off = json.loads(out)["prediction"]
    assert off["max_dev_m"] > 0.5 and off["complete"] and len(off["path_x_m"]) > 10
    rc, out, _ = _plan_cli(capsys, str(f), "--json", "--param", "VFO_WMAX=2",
                           "--corridor", "0.25", "--auto-eta")
    on = json.loads(out)
    assert rc == 0 and on["prediction"]["max_dev_m"] <= 0.25
    assert on["prediction"]["path_length_m"] < off["path_length_m"]
    assert any(w["eta"] != 3.5 for w in on["waypoints"]) and on["notes"]
    rc, out, _ = _plan_cli(capsys, str(f), "--corridor", "0.25")
    assert rc == 0 and "largest distance from the segments" in out
    rc, _, err = _plan_cli(capsys, str(f), "--corridor", "0.001")
    assert rc == 2 and "corridor 0.001 m cannot be kept" in err


def test_plan_geojson_needs_an_origin_for_a_local_mission(capsys, tmp_path):
    import json

    out_f = tmp_path / "path.geojson"
    rc, _, err = _plan_cli(capsys, "simA", "--geojson", str(out_f))
    assert rc == 2 and "--origin" in err and not out_f.exists()
    rc, _, _ = _plan_cli(capsys, "simA", "--geojson", str(out_f), "--origin", "52.0,21.0")
    assert rc == 0
    gj = json.loads(out_f.read_text())
    line = gj["features"][0]["geometry"]
    assert line["type"] == "LineString" and len(line["coordinates"]) > 10
    lon, lat = line["coordinates"][0]
    assert abs(lat - 52.0) < 1e-3 and abs(lon - 21.0) < 1e-3  # metres from the origin
    assert [f["properties"]["name"] for f in gj["features"][1:]] == [f"WP{i}" for i in range(1, 6)]


def test_plan_geojson_of_a_global_mission_is_about_its_home(capsys, tmp_path):
    import json
    from dataclasses import replace

    from vfo_rt.core.geo import ned_to_latlon
    from vfo_rt.mission.files import write_mission_file

    rows = []
    for it in sim_a():  # simA moved to latitude/longitude, home at (52, 21)
        lat, lon = ned_to_latlon(it.x + 4.0, it.y - 3.5, 52.0, 21.0)
        rows.append(replace(it, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, x=lat, y=lon))
    f, out_f = tmp_path / "g.waypoints", tmp_path / "g.geojson"
    write_mission_file(f, rows)
    rc, _, _ = _plan_cli(capsys, str(f), "--geojson", str(out_f))
    assert rc == 0
    feats = json.loads(out_f.read_text())["features"]
    assert feats[0]["geometry"]["coordinates"][0] == pytest.approx([21.0, 52.0], abs=1e-7)
    last = feats[-1]["geometry"]["coordinates"]  # WP5 at (1.5, 1.5) local = (5.5, -2) from home
    lat, lon = ned_to_latlon(5.5, -2.0, 52.0, 21.0)
    assert last == pytest.approx([lon, lat], abs=1e-7)


def test_a_limit_change_re_plans_a_shaped_mission():
    r = Rig()
    r.tick(5)
    r.set_param("VFO_CORRIDOR", 0.25)
    assert r.upload(sim_a()).type == mav.MAV_MISSION_ACCEPTED
    before = r.svc.route
    mark = len(r.got)
    r.set_param("VFO_WMAX", 1.0)
    assert r.svc.route is not before and "Re-planned after VFO_WMAX change" in r.texts(mark)
    assert r.svc._prepared.prediction.max_abs_u1_radps <= 1.0 + 1e-9


def test_under_way_the_prediction_starts_toward_the_current_item():
    """A mission replaced under way goes on toward its current item: the prediction (and so
    the corridor and fence checks) starts there, from the rover's pose, not at way-point 1."""
    items = square_mission()  # home (0,0); WP1 (3,0), WP2 (3,3), WP3 (0,3), WP4 (0,0)
    pose = (math.pi / 2, 3.0, 0.5)  # past WP1, heading east toward WP2
    whole = prepare_mission(items, values(), None, pose)
    on = prepare_mission(items, values(), None, pose, current_seq=2)
    assert whole.prediction is not None and on.prediction is not None
    assert on.prediction.complete and on.prediction.all_within_eps
    # the straight segments from the pose: to WP2 (2.5 m), WP3 (3 m), WP4 (3 m)
    assert on.prediction.polyline_length_m == pytest.approx(8.5)
    assert whole.prediction.polyline_length_m == pytest.approx(0.5 + 9.0)  # back to WP1 first
    assert on.prediction.duration_s < whole.prediction.duration_s
    assert on.prediction.max_dev_segment >= 2
    # an item past the last way-point: driving goes on toward the last one
    last = prepare_mission(items, values(), None, (0.0, 0.0, 2.0), current_seq=9)
    assert last.prediction is not None and last.prediction.polyline_length_m == pytest.approx(2.0)


@pytest.mark.parametrize("pose, current_seq", [(None, None), ((math.pi / 2, 3.0, 0.5), 2)])
def test_a_plan_predicted_afterwards_is_the_plan_predicted_at_once(pose, current_seq):
    """The service answers an upload before predicting it when nothing checks the path
    (planning.py): the prediction made afterwards is the one prepare_mission makes."""
    items = square_mission()
    now = prepare_mission(items, values(), None, pose, current_seq=current_seq)
    later = prepare_mission(items, values(), None, pose, predict=False, current_seq=current_seq)
    assert later.prediction is None
    done = predict_prepared(later)
    assert done.route is later.route  # the same route object: the installed mission's
    assert done.prediction == now.prediction and done.segment == now.segment
    assert predict_prepared(done) is done  # already predicted: nothing to do


def _polylines_and_paths(seed: int):
    """Polylines of 129-600 segments (a random walk, a zigzag crossing itself in 10 m, pairs
    of repeated vertices far from the origin) and paths along them, some points on vertices."""
    import numpy as np

    rng = np.random.default_rng(seed)
    for kind in range(3):
        n = int(rng.integers(129, 600))
        if kind == 0:
            vx, vy = np.cumsum(rng.normal(0, 1, n + 1)), np.cumsum(rng.normal(0, 1, n + 1))
        elif kind == 1:
            vx, vy = rng.uniform(-5, 5, n + 1), rng.uniform(-5, 5, n + 1)
        else:
            vx = np.repeat(rng.uniform(-1e4, 1e4, n // 2 + 1), 2)[:n + 1]
            vy = np.repeat(rng.uniform(-1e4, 1e4, n // 2 + 1), 2)[:n + 1]
        p = int(rng.integers(600, 3000))
        t = np.sort(rng.uniform(0, n, p))
        k = np.minimum(t.astype(int), n - 1)
        x = vx[k] + (t - k) * (vx[k + 1] - vx[k]) + rng.normal(0, 0.3, p)
        y = vy[k] + (t - k) * (vy[k + 1] - vy[k]) + rng.normal(0, 0.3, p)
        x[::97], y[::97] = vx[k[::97]], vy[k[::97]]
        yield x, y, vx, vy


@pytest.mark.parametrize("seed", range(4))
def test_long_polylines_give_the_same_distances_as_every_segment_over_every_point(seed):
    """Above BLOCKED_FROM_SEGMENTS the path is measured in blocks against the segments near
    them only: the same floats, bit for bit, as every segment over every point."""
    import numpy as np

    from vfo_rt.core import prediction as pr

    for x, y, vx, vy in _polylines_and_paths(seed):
        assert len(vx) - 1 > pr.BLOCKED_FROM_SEGMENTS and x.size > pr.BLOCK_POINTS
        every = np.sqrt(pr._each_segment_sq(x, y, [float(v) for v in vx],
                                            [float(v) for v in vy]))
        assert np.array_equal(pr.point_distances(x, y, vx, vy), every)
        assert np.array_equal(np.sqrt(pr._blocked_sq(x, y, vx, vy)), every)


def test_a_path_with_nan_is_measured_every_segment_over_every_point():
    import numpy as np

    from vfo_rt.core import prediction as pr

    x, y, vx, vy = next(_polylines_and_paths(7))
    x[5] = np.nan
    d = pr.point_distances(x, y, vx, vy)
    assert np.isnan(d[5]) and np.isfinite(np.delete(d, 5)).all()
    every = np.sqrt(pr._each_segment_sq(x, y, [float(v) for v in vx], [float(v) for v in vy]))
    assert np.array_equal(d, every, equal_nan=True)
