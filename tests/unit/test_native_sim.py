"""The compiled simulator (setup.py's copies of simulation/plant/unicycle) computes exactly the
numbers of the Python one, and is used only when built from the current sources.

The equality tests skip without a compiled build unless VFO_RT_REQUIRE_NATIVE is set (CI).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import math
import os
import warnings
from types import SimpleNamespace

import pytest

from vfo_rt.core import native, sim
from vfo_rt.core import plant as py_plant
from vfo_rt.core import simulation as py_sim
from vfo_rt.core.sensor import OdometrySensor, SensorParams
from vfo_rt.mavlink.params import PAPER_PARAMS, PARAM_DEFS, controller_config
from vfo_rt.mission.route import RouteSettings, build_route
from vfo_rt.testing.mission_set import mission_set

needs_native = pytest.mark.skipif(
    sim.IMPLEMENTATION != native.IMPL_NATIVE and not os.environ.get("VFO_RT_REQUIRE_NATIVE"),
    reason=f"simulator not compiled: {sim.IMPLEMENTATION_NOTE}",
)


@pytest.mark.skipif(not os.environ.get("VFO_RT_REQUIRE_NATIVE"), reason="CI only")
def test_ci_build_compiles_the_simulator() -> None:
    assert sim.IMPLEMENTATION == native.IMPL_NATIVE, sim.IMPLEMENTATION_NOTE


def _same(a: object, b: object) -> bool:
    """Equal to the last bit (NaN equal to NaN); a compiled float list may hold 1.0 for 1."""
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


FIELDS = ("passed", "complete", "mission_time_s", "end_time_s", "final_pose",
          "final_position_error_m", "final_orientation_error_rad", "max_abs_u1_radps",
          "max_abs_u2_mps", "trace", "path_x_m", "path_y_m")


def _run(simulate, plants, items, values, kind: str, record: bool):  # type: ignore[no-untyped-def]
    home = items[0]
    start = (0.0, home.x, home.y)
    route = build_route(items, RouteSettings(eta=float(values["VFO_ETA"])), None, start[1:])
    plant = sensor = None
    if kind != "ideal":
        plant = plants.DiffDrivePlant(plants.DiffDriveParams(accel_max_radps2=40.0), *start)
        sensor = OdometrySensor(SensorParams(0.0, 0.0, 1, 0.05, 11))  # no noise: the settle test would never pass
    res = simulate(route.plan, controller_config(values), start_pose=start,
                   rate_hz=float(values["VFO_RATE_HZ"]), t_max_s=300.0, plant=plant,
                   sensor=sensor, record=record, record_path=not record)
    return [getattr(res, f) for f in FIELDS]


@needs_native
@pytest.mark.parametrize("kind", ["ideal", "diffdrive+sensor"])
def test_compiled_simulator_gives_the_python_numbers(kind: str) -> None:
    defaults = {d.name: d.default for d in PARAM_DEFS}
    paper = {**defaults, **PAPER_PARAMS, "VFO_RATE_HZ": 100}
    missions = mission_set(3, 21)
    completed = []
    for k, (name, items) in enumerate(missions.items()):
        values = paper if name in ("simA", "simB") else {**defaults, "VFO_ETA": 1.5 + 0.4 * k}
        record = k % 2 == 0
        a = _run(py_sim.simulate, py_plant, items, values, kind, record)
        b = _run(sim.simulate, sim, items, values, kind, record)
        completed.append(a[1])
        for f, x, y in zip(FIELDS, a, b, strict=True):
            assert _same(x, y), (name, f)
    assert all(completed)


# -- choosing (runs with or without a build) -------------------------------------------------
def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _setup(monkeypatch, tmp_path, stamped: str, on_disk: str, suffix: str | None = None):  # type: ignore[no-untyped-def]
    monkeypatch.delenv(native.PURE_ENV, raising=False)
    ext = importlib.machinery.EXTENSION_SUFFIXES[0] if suffix is None else suffix
    src = tmp_path / "simulation.py"
    src.write_text(on_disk)
    source_mod = SimpleNamespace(__file__=str(src))
    compiled = SimpleNamespace(__file__="/x/_simulation_native" + ext,
                               SOURCE_SHA256=_digest(stamped), name="compiled")
    monkeypatch.setattr(sim.importlib, "import_module", lambda name: compiled)
    python = (SimpleNamespace(name="python sim"), SimpleNamespace(name="python plant"))
    copies = (("a", source_mod), ("b", source_mod))
    return copies, python


def test_choose_takes_a_current_build(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    copies, python = _setup(monkeypatch, tmp_path, "x = 1\n", "x = 1\n")
    s, p, impl, _ = sim.choose(copies, native.IMPL_NATIVE, python)  # type: ignore[arg-type]
    assert impl == native.IMPL_NATIVE and s.name == p.name == "compiled"


def test_choose_refuses_a_stale_build(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    copies, python = _setup(monkeypatch, tmp_path, "x = 1\n", "x = 2\n")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s, p, impl, why = sim.choose(copies, native.IMPL_NATIVE, python)  # type: ignore[arg-type]
    assert impl == native.IMPL_PYTHON and "rebuild" in why and (s, p) == python
    assert any("rebuild" in str(x.message) for x in w)


def test_choose_needs_the_compiled_controller_and_an_extension(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    copies, python = _setup(monkeypatch, tmp_path, "x = 1\n", "x = 1\n")
    _s, _p, impl, why = sim.choose(copies, native.IMPL_PYTHON, python)  # type: ignore[arg-type]
    assert impl == native.IMPL_PYTHON and "controller" in why
    copies, python = _setup(monkeypatch, tmp_path, "x = 1\n", "x = 1\n", suffix=".py")
    _s, _p, impl, why = sim.choose(copies, native.IMPL_NATIVE, python)  # type: ignore[arg-type]
    assert impl == native.IMPL_PYTHON and why == "simulator not compiled"
    monkeypatch.setenv(native.PURE_ENV, "1")
    assert sim.choose(copies, native.IMPL_NATIVE, python)[2] == native.IMPL_PYTHON  # type: ignore[arg-type]
