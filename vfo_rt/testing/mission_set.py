"""A seeded set of missions to judge path shape and gains on: the paper's SimA and SimB,
random missions, a square and a zig-zag, as local-frame QGC WPL files.

    python -m vfo_rt.testing.mission_set OUT_DIR [--random 20] [--seed 15]

Random missions: 4 to 8 way-points in a 10 m x 10 m box, at least 1 m apart, forward
driving, the final yaw random. The same seed always writes the same files.
"""

from __future__ import annotations

import argparse
import math
import random
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

from vfo_rt.mission.files import builtin_mission, read_mission_file, write_mission_file
from vfo_rt.mission.items import MissionItem

_FRAME = mav.MAV_FRAME_LOCAL_NED
_WP = mav.MAV_CMD_NAV_WAYPOINT
DEFAULT_SEED = 15
DEFAULT_RANDOM = 20


def local_mission(
    points_m: list[tuple[float, float]], final_yaw_deg: float, eps_m: float = 0.005
) -> list[MissionItem]:
    """Home at the first point, then way-points (x north, y east) with acceptance radius eps_m;
    the last one carries the final yaw."""
    rows = [MissionItem(0, _FRAME, _WP, x=points_m[0][0], y=points_m[0][1])]
    for i, (x, y) in enumerate(points_m[1:], start=1):
        yaw = final_yaw_deg if i == len(points_m) - 1 else 0.0
        rows.append(MissionItem(i, _FRAME, _WP, param2=eps_m, param4=yaw, x=x, y=y))
    return rows


def random_mission(rng: random.Random) -> list[MissionItem]:
    n = rng.randint(4, 8)
    pts: list[tuple[float, float]] = [(0.0, 0.0)]
    while len(pts) < n + 1:
        p = (rng.uniform(-5.0, 5.0), rng.uniform(-5.0, 5.0))
        if math.dist(p, pts[-1]) >= 1.0:
            pts.append((round(p[0], 3), round(p[1], 3)))
    return local_mission(pts, round(rng.uniform(-180.0, 180.0), 1))


def square_mission(side_m: float = 3.0) -> list[MissionItem]:
    s = side_m
    return local_mission([(0.0, 0.0), (s, 0.0), (s, s), (0.0, s), (0.0, 0.0)], -90.0)


def zigzag_mission(legs: int = 6, step_m: float = 1.5, width_m: float = 2.0) -> list[MissionItem]:
    pts = [(0.0, 0.0)] + [(step_m * (i + 1), width_m * (i % 2)) for i in range(legs)]
    return local_mission(pts, 0.0)


def mission_set(n_random: int = DEFAULT_RANDOM, seed: int = DEFAULT_SEED
                ) -> dict[str, list[MissionItem]]:
    """name -> mission, in a fixed order."""
    out = {name: read_mission_file(builtin_mission(name)) for name in ("simA", "simB")}
    rng = random.Random(seed)
    for k in range(n_random):
        out[f"random{k:02d}"] = random_mission(rng)
    out["square3m"] = square_mission()
    out["zigzag"] = zigzag_mission()
    return out


def write_mission_set(out_dir: Path, n_random: int = DEFAULT_RANDOM, seed: int = DEFAULT_SEED
                      ) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, items in mission_set(n_random, seed).items():
        path = out_dir / f"{name}.waypoints"
        write_mission_file(path, items)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--random", type=int, default=DEFAULT_RANDOM, help="random missions (20)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="their seed (15)")
    a = ap.parse_args(argv)
    for p in write_mission_set(a.out_dir, a.random, a.seed):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
