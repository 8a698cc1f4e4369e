"""Driving scenarios: odom_faults (odometry dropped or delayed), vehicle_cut (the vehicle link
cut mid-drive) and gcs_lost (the ground station gone mid-drive).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

from tools.fault_relay import TcpRelay
from tools.reliability.missions import sima
from tools.reliability.rig import (
    LO,
    SIMA_WAYPOINTS,
    START,
    Checks,
    ScenarioResult,
    SimMonitor,
    Trial,
    UdpListener,
    _check_completion,
    _in_order,
    _prepare_drive,
    _run_trials,
    _start_auto,
    _wait_reached,
    log,
    trial_gcs,
    trial_harness,
)
from vfo_rt.mavlink import modes
from vfo_rt.testing import (
    accepted,
    start_service,
    start_sim,
)

# ---- scenario 2: odom_faults ----------------------------------------------------------------
ODOM_FAULTS: dict[str, tuple[str, ...]] = {
    "drop 10%": ("--odom-drop", "0.1"),
    "delay 20 ms": ("--odom-delay", "1"),
}


def _drive_sima(sim_args: Sequence[str], svc_args: Sequence[str] = ()) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--speedup", "5", "--start", START, *sim_args)
        svc, gport = start_service(rig, port, "--clock", "vehicle", "--no-state", *svc_args)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if _prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks):
            t = time.monotonic()
            _check_completion(gcs, checks, 60.0)
            checks.info["wall_s"] = round(time.monotonic() - t, 2)
            m = gcs.position()
            if m is not None:
                checks.info["final_error_m"] = round(math.hypot(m.x - 1.5, m.y - 1.5), 4)
            lost = [t for _, t in gcs.texts if "Odometry lost" in t]
            checks.info["odometry_lost_texts"] = len(lost)
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


def odom_faults(trials: int = 1, *, seed: int = 1, parallel: bool = False) -> ScenarioResult:
    """SimA at --speedup 5 (service --clock vehicle, decel profile) with 10 % of the odometry
    samples dropped, and separately with odometry one sample (20 ms) late."""
    t0 = time.monotonic()
    jobs: list[Callable[[], Trial]] = []
    names: list[str] = []
    for k in range(trials):
        for name, args in ODOM_FAULTS.items():
            extra = (*args, "--seed", str(seed + k)) if "drop" in name else args
            jobs.append(lambda extra=extra: _drive_sima(extra))
            names.append(name)
    out = _run_trials(jobs, parallel)
    notes = []
    for name, tr in zip(names, out):
        tr.info["fault"] = name
        log(f"odom_faults {name}: {tr.outcome} {tr.problems} {tr.info}")
    for name in ODOM_FAULTS:
        errs = [t.info.get("final_error_m") for t in out if t.info.get("fault") == name]
        notes.append(f"{name}: final err {errs} m")
    return ScenarioResult("odom_faults", out, time.monotonic() - t0, notes)


# ---- scenario 3: vehicle_cut ----------------------------------------------------------------
def vehicle_cut(
    trials: int = 1,
    *,
    cut_s: float = 2.0,
    speedup: float = 5.0,
    guided_timeout_s: float = 3.0,
    resume_s: float = 12.0,
    diagnose: bool = True,
) -> ScenarioResult:
    """The service <-> simulator TCP link cut for cut_s (wall) in the middle of SimA: the
    rover must stop within the firmware's guided timeout, the service must say so, and the
    mission must resume by itself within resume_s of the link's return. With `diagnose`, a
    mission that did not resume is re-armed and set to AUTO once more, to see if that helps."""
    t0 = time.monotonic()
    out = [
        _vehicle_cut_trial(cut_s, speedup, guided_timeout_s, resume_s, diagnose)
        for _ in range(trials)
    ]
    for tr in out:
        log(f"vehicle_cut: {tr.outcome} {tr.problems} {tr.info}")
    notes = [
        f"moved {[t.info.get('moved_for_sim_s') for t in out]} s (sim) into the cut",
        f"resumed by itself {[t.info.get('resumed_by_itself') for t in out]}",
    ]
    if any("completes_after_rearm" in t.info for t in out):
        notes.append(f"after re-arm {[t.info.get('completes_after_rearm') for t in out]}")
    return ScenarioResult("vehicle_cut", out, time.monotonic() - t0, notes)


def _vehicle_cut_trial(
    cut_s: float, speedup: float, guided_timeout_s: float, resume_s: float, diagnose: bool
) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(
            rig,
            "--speedup",
            f"{speedup:g}",
            "--start",
            START,
            "--guided-timeout",
            f"{guided_timeout_s:g}",
        )
        relay = TcpRelay(0, (LO, port), seed=0).start()
        rig.stack.callback(relay.stop)
        monitor = SimMonitor(port)
        rig.stack.callback(monitor.close)
        svc, gport = start_service(rig, relay.port, "--clock", "vehicle", "--no-state")
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not (_prepare_drive(gcs, sima(), checks) and _start_auto(gcs, checks)):
            return checks.trial()
        if not checks.need(_wait_reached(gcs, 1, 30.0), "way-point 1 never reached"):
            return checks.trial()
        gcs.idle(0.3)  # well into segment 2, at cruise speed
        before = monitor.latest()
        t_cut = time.monotonic()
        relay.cut(cut_s)
        gcs.idle(cut_s - (time.monotonic() - t_cut))
        t_back = t_cut + cut_s
        lost = gcs.text_seen(r"Odometry lost", t_cut)
        checks.need(lost is not None, "no 'Odometry lost' STATUSTEXT during the cut")
        if lost is not None:
            checks.info["lost_after_s"] = round(lost[0] - t_cut, 3)
        samples = [s for s in monitor.odom if t_cut <= s[0] < t_back]
        if checks.need(before is not None and len(samples) > 10, "no simulator pose samples"):
            assert before is not None
            t_sim0 = before[1]
            checks.info["speed_at_cut"] = round(before[4], 3)
            checks.need(abs(before[4]) > 0.05, "vehicle was not moving when the link was cut")
            moving = [s for s in samples if abs(s[4]) > 1e-9]
            last_move_ms = (moving[-1][1] - t_sim0) if moving else 0
            checks.info["moved_for_sim_s"] = round(last_move_ms / 1000, 3)
            limit_ms = (guided_timeout_s + 0.5) * 1000
            checks.safe(
                last_move_ms <= limit_ms,
                f"kept driving {last_move_ms / 1000:.2f} s (sim) after the cut, "
                f"guided timeout {guided_timeout_s:g} s",
            )
            end = samples[-1]
            moved = math.hypot(end[2] - before[2], end[3] - before[3])
            checks.info["moved_during_cut_m"] = round(moved, 3)
            checks.need(end[1] - t_sim0 > limit_ms, "cut too short to see the firmware stop")
        since = time.monotonic()
        checks.need(
            gcs.wait_text(r"Odometry back", 10.0, t_cut),
            "no 'Odometry back' after the link returned",
        )
        resumed = _check_completion(gcs, checks, resume_s, since)
        checks.info["resumed_by_itself"] = resumed
        if not resumed:
            # Diagnosis for the report: what state was it left in, does a re-arm help?
            hb = gcs.modes[-1] if gcs.modes else None
            checks.info["left_in"] = None if hb is None else {"mode": hb[1], "armed": hb[2]}
            later = time.monotonic()
            if diagnose and accepted(gcs.arm()) and accepted(gcs.set_mode(modes.AUTO)):
                checks.info["completes_after_rearm"] = bool(gcs.wait_text(
                    r"Mission complete", resume_s, later
                ))
        checks.info["relay"] = {
            "accepted": relay.counters.accepted,
            "refused": relay.counters.refused,
        }
        if checks.live or checks.unsafe:
            checks.info["texts"] = [t for _, t in gcs.texts][-12:]
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


# ---- scenario 4: gcs_lost -------------------------------------------------------------------
def gcs_lost(
    trials: int = 1, *, timeout_s: float = 2.0, speedup: float = 5.0, parallel: bool = False
) -> ScenarioResult:
    """The ground station goes silent right after AUTO. FS_GCS_ENABLE=1: HOLD about
    FS_GCS_TIMEOUT later, and the rover stops; FS_GCS_ENABLE=0: the mission completes."""
    t0 = time.monotonic()
    enables = [e for _ in range(trials) for e in (1, 0)]
    jobs: list[Callable[[], Trial]] = [
        lambda e=e: _gcs_lost_trial(e, timeout_s, speedup) for e in enables
    ]
    out = _run_trials(jobs, parallel)
    for enable, tr in zip(enables, out):
        tr.info["FS_GCS_ENABLE"] = enable
        log(f"gcs_lost enable={enable}: {tr.outcome} {tr.problems} {tr.info}")
    holds = [t.info.get("hold_after_s") for t in out if t.info.get("FS_GCS_ENABLE") == 1]
    return ScenarioResult("gcs_lost", out, time.monotonic() - t0, [f"HOLD after {holds} s"])


def _gcs_lost_trial(enable: int, timeout_s: float, speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        _sim, port = start_sim(rig, "--speedup", f"{speedup:g}", "--start", START)
        listener = UdpListener()
        rig.stack.callback(listener.close)
        svc, gport = start_service(
            rig, port, "--clock", "vehicle", "--no-state", more_gcs=[f"udpout:{LO}:{listener.port}"]
        )
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        params = {"FS_GCS_ENABLE": enable, "FS_GCS_TIMEOUT": timeout_s}
        if not (_prepare_drive(gcs, sima(), checks, params) and _start_auto(gcs, checks)):
            return checks.trial()
        gcs.beating = False  # from here on the ground station is silent
        last_beat = gcs.last_beat
        while listener.recv(0.0):
            pass  # what was queued before AUTO
        seen_auto = False
        hold_text = hold_hb = complete = None
        reached: list[int] = []
        poses: list[tuple[float, float, float]] = []
        horizon = last_beat + (timeout_s + 4.0 if enable else 40.0)
        while time.monotonic() < horizon:
            for t, m in listener.recv(horizon - time.monotonic()):
                typ = m.get_type()
                if typ == "STATUSTEXT":
                    text = str(m.text)
                    if "ground station lost" in text and hold_text is None:
                        hold_text = t
                    if "Mission complete" in text and complete is None:
                        complete = t
                elif typ == "HEARTBEAT" and m.get_srcComponent() == 1:
                    seen_auto = seen_auto or m.custom_mode == modes.AUTO
                    if (
                        seen_auto
                        and m.custom_mode == modes.HOLD
                        and hold_hb is None
                        and complete is None
                    ):
                        hold_hb = t
                elif typ == "MISSION_ITEM_REACHED":
                    reached.append(int(m.seq))
                elif typ == "LOCAL_POSITION_NED":
                    poses.append((t, m.x, m.y))
            if enable and hold_hb is not None and time.monotonic() > hold_hb + 1.5:
                break
            if not enable and complete is not None:
                break
        checks.info["reached"] = reached
        if enable:
            hold = hold_text if hold_text is not None else hold_hb
            ok = checks.safe(
                hold is not None and hold_hb is not None,
                "no HOLD after the ground station went silent",
            )
            if ok:
                assert hold is not None
                after = hold - last_beat
                checks.info["hold_after_s"] = round(after, 2)
                checks.need(after >= timeout_s - 0.1, f"HOLD too early ({after:.2f} s)")
                checks.safe(after <= timeout_s + 1.5, f"HOLD too late ({after:.2f} s)")
                checks.need(
                    complete is None or complete > hold,
                    "mission completed before the failsafe: scenario too short",
                )
                still = [p for p in poses if hold + 0.3 <= p[0] <= hold + 1.3]
                if checks.need(len(still) >= 3, "no positions after HOLD"):
                    d = max(math.hypot(p[1] - still[0][1], p[2] - still[0][2]) for p in still)
                    checks.info["moved_after_hold_m"] = round(d, 4)
                    checks.safe(d < 0.005, f"rover still moving after HOLD ({d:.3f} m)")
        else:
            checks.need(hold_text is None, "went to HOLD although FS_GCS_ENABLE=0")
            checks.need(complete is not None, "mission did not complete without the GCS")
            checks.need(_in_order(reached, SIMA_WAYPOINTS), f"reached {reached}")
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
    return checks.trial()


