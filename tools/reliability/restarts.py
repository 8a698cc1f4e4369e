"""Restart scenarios: sigkill_restart (the service killed and restarted mid-mission),
state_store (a saver killed mid-write) and sim_restart (the simulator restarted).
"""

from __future__ import annotations

import logging
import math
import random
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from tools.reliability.missions import (
    _download,
    sima,
)
from tools.reliability.rig import (
    CLEAN,
    CORRUPT,
    ROOT,
    START,
    SUCCESS,
    Checks,
    ScenarioResult,
    SimMonitor,
    Trial,
    _check_completion,
    _f32,
    _prepare_drive,
    _start_auto,
    _wait_reached,
    log,
    trial_gcs,
    trial_harness,
)
from vfo_rt.mavlink import modes
from vfo_rt.testing import (
    free_port,
    same_mission,
    start_service,
    start_sim,
)

# ---- scenario 5: sigkill_restart ------------------------------------------------------------
RESTART_PARAMS = {"FS_GCS_TIMEOUT": 7.5, "VFO_YAW_TOL": 0.004, "VFO_K1": 12.5}


def sigkill_restart(
    trials: int = 1, *, still_s: float = 2.0, speedup: float = 5.0
) -> ScenarioResult:
    """SIGKILL the service mid-mission, restart it on the same state dir: mission and
    parameters back, HOLD and disarmed, no motion for still_s, then the mission completes."""
    t0 = time.monotonic()
    out = [_sigkill_trial(still_s, speedup) for _ in range(trials)]
    for tr in out:
        log(f"sigkill_restart: {tr.outcome} {tr.problems} {tr.info}")
    return ScenarioResult("sigkill_restart", out, time.monotonic() - t0)


def _sigkill_trial(still_s: float, speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        state = rig.dir / "state"
        _sim, port = start_sim(rig, "--speedup", f"{speedup:g}", "--start", START)
        gport = free_port()
        args = ("--clock", "vehicle", "--state-dir", str(state))
        svc, _ = start_service(rig, port, *args, gcs_port=gport)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)  # closed below already; a second close is harmless
        gcs.wait_service()
        items = sima()
        if not (_prepare_drive(gcs, items, checks, RESTART_PARAMS) and _start_auto(gcs, checks)):
            return checks.trial()
        checks.need(_wait_reached(gcs, 2, 30.0), "way-point 2 never reached before the kill")
        svc.send_signal(signal.SIGKILL)
        svc.wait(5)
        gcs.close()
        svc2, _ = start_service(rig, port, *args, gcs_port=gport)
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        hb = gcs.wait_service()
        checks.safe(hb.custom_mode == modes.HOLD, f"restarted in mode {hb.custom_mode}, not HOLD")
        checks.safe(not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, "restarted armed")
        held = _download(gcs.conn)
        checks.safe(
            held is not None and same_mission(held, items),
            "mission after restart differs from the uploaded one",
        )
        for name, value in {"VFO_PROFILE": 1, **RESTART_PARAMS}.items():
            m = gcs.read_param(name)
            checks.safe(
                m is not None and _f32(m.param_value) == _f32(value),
                f"{name} after restart: {None if m is None else m.param_value}, want {value}",
            )
        first = gcs.position(5.0)
        if checks.need(first is not None, "no LOCAL_POSITION_NED after restart"):
            gcs.idle(0.3)
            p0 = gcs.position()
            samples = []
            deadline = time.monotonic() + still_s
            while time.monotonic() < deadline:
                m = gcs.recv(["LOCAL_POSITION_NED"], deadline - time.monotonic())
                if m is not None:
                    samples.append(m)
            if checks.need(p0 is not None and len(samples) >= 5, "too few positions"):
                assert p0 is not None
                d = max(math.hypot(m.x - p0.x, m.y - p0.y) for m in samples)
                checks.info["moved_while_disarmed_m"] = round(d, 6)
                checks.safe(d < 1e-3, f"rover moved {d:.4f} m after the restart, disarmed")
                span = (samples[-1].time_boot_ms - p0.time_boot_ms) / 1000
                checks.need(span > 0.5 * still_s, f"positions span only {span:.2f} s (sim)")
        hbs = [m for m in gcs.modes if m[1] != modes.HOLD or m[2]]
        checks.safe(not hbs, f"left HOLD/disarmed by itself: {hbs[:1]}")
        since = time.monotonic()
        if _start_auto(gcs, checks):
            _check_completion(gcs, checks, 60.0, since, expect=[5])
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc2)
    return checks.trial()


# ---- scenario 5b: state_store ---------------------------------------------------------------
_SAVER = r"""
import sys
from vfo_rt.io.state_store import StateStore
st = StateStore(sys.argv[1])
prev = st.load("s")
n = prev["n"] + 1 if isinstance(prev, dict) else 0
for i in range(n, n + 1_000_000):
    st.save("s", {"n": i, "pad": "x" * (i % 997), "sum": i * 7 + i % 997})
    if i == n:
        print("saving", flush=True)
"""


def state_store(kills: int = 20, *, seed: int = 1) -> ScenarioResult:
    """StateStore against interrupted writes: (a) the main file truncated at every byte offset
    and with every byte corrupted, load() must give the new or the previous copy; (b) a child
    process saving in a loop, SIGKILLed at random moments: load() gives a complete record,
    never older than the last one loaded."""
    from vfo_rt.io.state_store import StateStore

    t0 = time.monotonic()
    out: list[Trial] = []
    rng = random.Random(seed)
    tmp = Path(tempfile.mkdtemp(prefix="vfo-rel-state-"))
    quiet = logging.getLogger("vfo_rt.io.state_store")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # "using backup" is the expected outcome here, many times
    try:
        old = {"items": [{"seq": 0, "x": 1.5}], "current": 0, "nan": math.nan}
        new = {"items": [{"seq": 0, "x": -2.25}, {"seq": 1, "x": 3.0}], "current": 1}
        st = StateStore(tmp / "a")
        st.save("m", old)
        st.save("m", new)
        main = st.path("m")
        good = main.read_bytes()

        def judge(what: str, got: Any, allowed: list[Any]) -> Trial:
            if any(_same_json(got, a) for a in allowed):
                return Trial(SUCCESS)
            return Trial(CORRUPT, [f"{what}: load gave {str(got)[:60]!r}"])

        for k in range(len(good)):
            main.write_bytes(good[:k])
            out.append(judge(f"truncated at {k}", st.load("m"), [old]))
            bad = bytearray(good)
            bad[k] ^= 0xFF
            main.write_bytes(bytes(bad))
            out.append(judge(f"byte {k} flipped", st.load("m"), [old, new]))
        main.write_bytes(good)
        # A save over a corrupt main keeps the good backup.
        main.write_bytes(good[: len(good) // 2])
        st.save("m", {"third": 3})
        main.write_bytes(b"")
        out.append(judge("corrupt main, saved, main lost", st.load("m"), [old]))
        # (b) kill a saving process
        d = tmp / "b"
        last_n = -1
        for k in range(kills):
            p = subprocess.Popen(
                [sys.executable, "-c", _SAVER, str(d)],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
            try:
                ready, _, _ = select.select([p.stdout], [], [], 10.0)
                if not ready or not p.stdout or not p.stdout.readline():
                    out.append(Trial(CLEAN, [f"kill {k}: saver did not start"]))
                    continue
                time.sleep(rng.uniform(0.0, 0.05))
            finally:
                p.kill()
                p.wait(5)
                if p.stdout:
                    p.stdout.close()
            got = StateStore(d).load("s")
            ok = (
                isinstance(got, dict)
                and isinstance(got.get("n"), int)
                and got["n"] >= last_n
                and got.get("pad") == "x" * (got["n"] % 997)
                and got.get("sum") == got["n"] * 7 + got["n"] % 997
            )
            if ok:
                last_n = got["n"]
                out.append(Trial(SUCCESS, [], {"n": got["n"]}))
            else:
                out.append(Trial(CORRUPT, [f"kill {k}: load gave {str(got)[:60]!r}"]))
    finally:
        quiet.setLevel(level)
        shutil.rmtree(tmp, ignore_errors=True)
    notes = [
        f"{2 * len(good)} truncations/flips of a {len(good)} B file, {kills} kills,"
        f" {last_n + 1} saves"
    ]
    return ScenarioResult("state_store", out, time.monotonic() - t0, notes)


def _same_json(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_json(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_json(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


# ---- scenario 6: sim_restart ----------------------------------------------------------------
def sim_restart(trials: int = 1, *, speedup: float = 5.0) -> ScenarioResult:
    """The simulator stopped and started again on the same port under a running service."""
    t0 = time.monotonic()
    out = [_sim_restart_trial(speedup) for _ in range(trials)]
    for tr in out:
        log(f"sim_restart: {tr.outcome} {tr.problems} {tr.info}")
    return ScenarioResult("sim_restart", out, time.monotonic() - t0)


def _sim_restart_trial(speedup: float) -> Trial:
    checks = Checks()
    with trial_harness() as rig:
        # The simulator's default odometry rate is made 25 Hz, the service asks for 50 Hz:
        # 20 ms between samples shows it requested the streams again after the restart.
        sim_args = ("--speedup", f"{speedup:g}", "--start", START, "--odom-rate", "25")
        sim, port = start_sim(rig, *sim_args)
        svc, gport = start_service(rig, port, "--clock", "vehicle", "--no-state")
        gcs = trial_gcs(gport)
        rig.stack.callback(gcs.close)
        gcs.wait_service()
        if not _prepare_drive(gcs, sima(), checks):
            return checks.trial()
        last = gcs.position()
        old_ms = last.time_boot_ms if last is not None else 2**32
        t_stop = time.monotonic()
        rig.stop(sim)
        checks.need(gcs.wait_text(r"Odometry lost", 3.0, t_stop), "no 'Odometry lost'")
        gcs.idle(0.5)
        sim2, port2 = start_sim(rig, *sim_args, port=port)
        checks.info["restart_s"] = round(time.monotonic() - t_stop, 2)
        monitor = SimMonitor(port2)
        rig.stack.callback(monitor.close)
        back = gcs.wait_text(r"Odometry back", 10.0, t_stop)
        checks.need(back, "no 'Odometry back' after the simulator restarted")
        # the new simulator's clock starts at 0: the service must follow it back
        m = gcs.recv(["LOCAL_POSITION_NED"], 5.0, lambda m: m.time_boot_ms < old_ms)
        checks.need(m is not None, "service does not report the new simulator's time base")
        deadline = time.monotonic() + 5.0
        period = None
        while time.monotonic() < deadline:
            gcs.idle(0.2)
            ms = [s[1] for s in list(monitor.odom)[-20:]]
            if len(ms) >= 10:
                period = float(np.median(np.diff(ms)))
                if period <= 25:
                    break
        checks.info["sim_odometry_period_ms"] = period
        checks.need(
            period is not None and period <= 25,
            f"streams not requested again (ODOMETRY every {period} ms, default 40)",
        )
        since = time.monotonic()
        if _start_auto(gcs, checks):
            _check_completion(gcs, checks, 60.0, since)
        if checks.live or checks.unsafe:
            checks.info["service_log"] = rig.tail(svc)
            checks.info["texts"] = [t for _, t in gcs.texts][-10:]
        del sim2
    return checks.trial()


