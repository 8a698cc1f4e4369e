"""`vfo-rt simulate`'s plant options: the models `vfo-sim` runs (vfo_rt.core.plant/sensor),
under vfo-sim's option names where they do not clash with the controller's own options."""

from __future__ import annotations

import argparse
import math

from vfo_rt.core.plant import Plant
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.core.sim import DiffDriveParams, DiffDrivePlant, IdealPlant  # compiled when built


def add_plant_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("plant (as vfo-sim's options; default: the ideal unicycle)")
    g.add_argument("--plant", choices=("ideal", "diffdrive"), default="ideal")
    g.add_argument("--plant-track-width", type=float, default=0.5, metavar="M",
                   help="diffdrive: distance between the wheels (vfo-sim --track-width)")
    g.add_argument("--wheel-radius", type=float, default=0.1, metavar="M")
    g.add_argument("--plant-wheel-max", type=float, default=20.0, metavar="RAD/S",
                   help="diffdrive: max wheel angular speed (vfo-sim --wheel-max)")
    g.add_argument("--wheel-tau", type=float, default=0.05, metavar="S",
                   help="diffdrive: wheel speed lag time constant (0 = none)")
    g.add_argument("--accel-max", type=float, default=None, metavar="RAD/S2",
                   help="diffdrive: max wheel angular acceleration (default: unlimited)")
    g.add_argument("--wheel-saturation", choices=("scale", "clip"), default="scale")
    g.add_argument("--noise-pos", type=float, default=0.0, metavar="M", help="position std")
    g.add_argument("--noise-yaw", type=float, default=0.0, metavar="RAD", help="yaw std")
    g.add_argument("--odom-delay", type=int, default=0, metavar="N", help="delay in samples")
    g.add_argument("--odom-drop", type=float, default=0.0, metavar="P", help="drop probability")
    g.add_argument("--seed", type=int, default=0, help="random seed of noise and drops")


def make_plant(args: argparse.Namespace, start: tuple[float, float, float]
               ) -> tuple[Plant, OdometrySensor | None]:
    """The plant at `start` (theta, x, y), and the sensor when it is not a perfect one.
    Raises ValueError for bad values."""
    plant: Plant
    if args.plant == "diffdrive":
        accel = math.inf if args.accel_max is None else args.accel_max
        params = DiffDriveParams(args.plant_track_width, args.wheel_radius, args.plant_wheel_max,
                                 args.wheel_tau, accel, args.wheel_saturation)
        plant = DiffDrivePlant(params, *start)
    else:
        plant = IdealPlant(*start)
    sp = SensorParams(args.noise_pos, args.noise_yaw, args.odom_delay, args.odom_drop, args.seed)
    perfect = SensorParams(seed=args.seed)
    return plant, (None if sp == perfect else OdometrySensor(sp))
