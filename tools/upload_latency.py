"""How long an upload takes to be answered with the prediction (issue 15: within 1 s for a
20-way-point mission, VFO_AUTO_ETA on too). Prints the figures; not a test.

    python3 -m tools.upload_latency

1) prepare_mission alone (the planning the service does before MISSION_ACK), in-process;
2) through real processes: vfo-sim and vfo-rt on loopback, a scripted ground station, time from
   the MISSION_COUNT to the MISSION_ACK (the item transfer included).
"""

from __future__ import annotations

import math
import random
import time

from vfo_rt.mavlink.mission_plan import prepare_mission
from vfo_rt.mavlink.params import ParamStore
from vfo_rt.testing import GroundStation, Harness, start_service, start_sim
from vfo_rt.testing.mission_set import local_mission

SETTINGS = {"default": {}, "corridor 0.25": {"VFO_CORRIDOR": 0.25},
            "auto-eta": {"VFO_AUTO_ETA": 1}, "auto-eta + corridor 0.25":
            {"VFO_AUTO_ETA": 1, "VFO_CORRIDOR": 0.25}}


def mission20(seed: int = 20) -> list:
    rng = random.Random(seed)
    pts = [(0.0, 0.0)]
    while len(pts) < 21:
        p = (rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0))
        if math.dist(p, pts[-1]) >= 1.0:
            pts.append((round(p[0], 3), round(p[1], 3)))
    return local_mission(pts, 45.0)


def main() -> int:
    items = mission20()
    base = ParamStore().snapshot()
    print("20 way-points, in-process prepare_mission (best of 3):")
    for name, extra in SETTINGS.items():
        best = math.inf
        for _ in range(3):
            t = time.perf_counter()
            prep = prepare_mission(items, {**base, **extra}, None, None)
            best = min(best, time.perf_counter() - t)
        pr = prep.prediction
        print(f"  {name:26} {best * 1000:6.0f} ms  (predicted {pr.duration_s:.0f} s, "
              f"max {pr.max_dev_m:.2f} m off, path +{100 * (pr.length_ratio - 1):.1f} %)")
    print("through vfo-sim + vfo-rt processes, MISSION_COUNT -> MISSION_ACK:")
    with Harness() as h:
        _sim, port = start_sim(h, "--start=0,0,0")
        _svc, gport = start_service(h, port, "--no-state")
        gcs = GroundStation(gport, harness=h)
        try:
            gcs.wait_heartbeat()
            for name, extra in SETTINGS.items():
                for k, v in {"VFO_CORRIDOR": 0.0, "VFO_AUTO_ETA": 0, **extra}.items():
                    gcs.ensure_param(k, float(v))
                t = time.perf_counter()
                gcs.upload(items)
                print(f"  {name:26} {(time.perf_counter() - t) * 1000:6.0f} ms")
        finally:
            gcs.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
