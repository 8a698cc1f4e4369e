"""The mypyc-compiled controller is the Python controller: same commands, same status, and it
is used only when built from the current source.

vfo_rt.core.vfo exports the chosen copy; controller.py itself is always the Python one, and
both are fed the same poses. Without a compiled build these
tests skip, unless VFO_RT_REQUIRE_NATIVE is set (CI sets it: the build must not silently fall
back to Python there).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import math
import os
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vfo_rt.core.vfo as ctl_mod
from tests.paper import paper_plan, start_pose
from vfo_rt.core import native
from vfo_rt.core.planner import Waypoint, plan
from vfo_rt.core.unicycle import step_exact, wrap_pi

NAMES = ("Limits", "ControllerConfig", "Status", "VfoController", "scale_to_limits")


PURE = native.load_python_controller()
COMPILED = ctl_mod.IMPLEMENTATION == native.IMPL_NATIVE

needs_native = pytest.mark.skipif(
    not COMPILED and not os.environ.get("VFO_RT_REQUIRE_NATIVE"),
    reason=f"controller not compiled: {ctl_mod.IMPLEMENTATION_NOTE}",
)


@pytest.mark.skipif(not os.environ.get("VFO_RT_REQUIRE_NATIVE"), reason="CI only")
def test_ci_build_is_compiled():
    assert COMPILED, ctl_mod.IMPLEMENTATION_NOTE


def _make(mod, p, limits_kw=None, **cfg):
    return mod.VfoController(p, mod.ControllerConfig(limits=mod.Limits(**(limits_kw or {})),
                                                     **cfg))


def _status(c) -> tuple:
    s = c.status
    return (s.segment, s.final_stage, s.complete, s.limit, list(s.passed), s.t_s)


def _close(a: float, b: float) -> bool:
    return a == b or abs(a - b) <= 1e-12 * max(1.0, abs(a), abs(b))


def _drive(p, limits_kw=None, steps=6000, events=None, **cfg):
    """Closed loop on the compiled controller; the pure one sees the same poses. Returns the
    number of steps compared."""
    a, b = _make(ctl_mod, p, limits_kw, **cfg), _make(PURE, p, limits_kw, **cfg)
    assert type(a).__module__ == native.NATIVE_MODULE and type(b).__module__ == PURE.__name__
    th, x, y = start_pose()
    for k in range(steps):
        t = k * 0.01
        if events and k in events:
            for c in (a, b):
                events[k](c)
        ua = a.step(t, wrap_pi(th), x, y)
        ub = b.step(t, wrap_pi(th), x, y)
        assert _close(ua[0], ub[0]) and _close(ua[1], ub[1]), (k, ua, ub)
        assert _status(a) == _status(b), k
        for f in ("theta_a_rad", "e_norm_m", "alpha_rad", "xtrack_m"):
            assert _close(getattr(a.status, f), getattr(b.status, f)), (k, f)
        if a.status.complete:
            return k
        th, x, y = step_exact(th, x, y, ua[0], ua[1], 0.01)
    return steps


@needs_native
@pytest.mark.parametrize("sim", ["SimA", "SimB"])
@pytest.mark.parametrize("profile", ["paper", "decel"])
def test_same_commands_along_the_paper_runs(sim, profile):
    n = _drive(paper_plan(sim), profile=profile)
    assert n < 6000  # both completed, on the same step


@needs_native
@pytest.mark.parametrize("limits_kw", [
    {"omega_max_radps": 2.0},
    {"v_max_mps": 0.2},
    {"track_width_m": 0.4, "wheel_speed_max_mps": 0.35},
])
def test_same_commands_under_limits(limits_kw):
    _drive(paper_plan("SimA"), limits_kw=limits_kw)


@needs_native
def test_same_after_resync_set_segment_and_replace_plan():
    p, q = paper_plan("SimA"), paper_plan("SimB")
    events = {
        300: lambda c: c.resync(),
        700: lambda c: c.set_segment(3),
        900: lambda c: c.replace_plan(q, 2),
        1200: lambda c: c.step(12.0, math.nan, 0.0, 0.0),  # a bad sample in between
    }
    _drive(p, events=events)


@needs_native
def test_argument_types_and_errors_match():
    p = paper_plan("SimA")
    a, b = _make(ctl_mod, p), _make(PURE, p)
    # ints and numpy floats are accepted as floats by both
    assert a.step(0, 0, 0, 0) == b.step(0, 0, 0, 0)
    v = np.float64(0.1)
    assert a.step(v, v, v, v) == b.step(v, v, v, v)
    for mod in (ctl_mod, PURE):
        with pytest.raises(Exception, match="segment must be in"):
            _make(mod, p).set_segment(99)
        with pytest.raises(Exception, match="omega_max_radps"):
            mod.Limits(omega_max_radps=-1.0)
        with pytest.raises(Exception, match="k1 must be"):
            mod.ControllerConfig(k1=math.nan)


@needs_native
@settings(max_examples=60, deadline=None)
@given(poses=st.lists(st.tuples(st.floats(-4, 4), st.floats(-3, 6), st.floats(-3, 6)),
                      min_size=1, max_size=40),
       wmax=st.sampled_from([0.0, 0.5, 3.0]))
def test_same_commands_for_arbitrary_pose_sequences(poses, wmax):
    wps = [Waypoint(2.0, 1.0, 1, 0.3, 0.5), Waypoint(0.0, 3.0, -1, 0.3, 0.5),
           Waypoint(3.0, 3.0, 1, 0.3, 0.5)]
    p = plan(wps, 0.5, 5.0, 3.5, start_xy=(0.0, 0.0))
    a = _make(ctl_mod, p, {"omega_max_radps": wmax})
    b = _make(PURE, p, {"omega_max_radps": wmax})
    for k, (th, x, y) in enumerate(poses):
        ua, ub = a.step(k * 0.01, th, x, y), b.step(k * 0.01, th, x, y)
        assert _close(ua[0], ub[0]) and _close(ua[1], ub[1])
        assert _status(a) == _status(b)


def _digest(text: str) -> str:
    """As setup.py stamps the compiled copy: SHA-256 of the source file's bytes."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# -- choosing the implementation (runs with or without a compiled build) -------------------
class _FakeCompiled:
    """Stands in for the compiled module so choose() can be tested without a build."""

    __file__ = "/x/_controller_native" + importlib.machinery.EXTENSION_SUFFIXES[0]

    def __init__(self, digest: str) -> None:
        self.SOURCE_SHA256 = digest
        for n in NAMES:
            setattr(self, n, f"compiled {n}")


def _python_module(tmp_path, source_text: str) -> SimpleNamespace:
    """Stands in for controller.py: its file holds `source_text`."""
    src = tmp_path / "controller.py"
    src.write_text(source_text)
    return SimpleNamespace(__file__=str(src), **{n: f"python {n}" for n in NAMES})


def _choose_with(monkeypatch, tmp_path, module, source_text: str):
    monkeypatch.setattr(native.importlib, "import_module", lambda name: module)
    mod, impl, why = native.choose(_python_module(tmp_path, source_text))
    return (impl, why), vars(mod)  # the names the chosen module exports


def test_choose_uses_a_current_build(monkeypatch, tmp_path):
    monkeypatch.delenv(native.PURE_ENV, raising=False)
    text = "x = 1\n"
    digest = _digest(text)
    (impl, _), ns = _choose_with(monkeypatch, tmp_path, _FakeCompiled(digest), text)
    assert impl == native.IMPL_NATIVE
    assert all(ns[n] == f"compiled {n}" for n in NAMES)


def test_choose_refuses_a_stale_build_and_warns(monkeypatch, tmp_path):
    monkeypatch.delenv(native.PURE_ENV, raising=False)
    stale = _FakeCompiled(_digest("x = 1\n"))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        (impl, why), ns = _choose_with(monkeypatch, tmp_path, stale, "x = 2\n")
    assert impl == native.IMPL_PYTHON and "rebuild" in why
    assert any("rebuild" in str(x.message) for x in w)
    assert all(ns[n] == f"python {n}" for n in NAMES)


def test_choose_ignores_the_uncompiled_copy(monkeypatch, tmp_path):
    monkeypatch.delenv(native.PURE_ENV, raising=False)
    text = "x = 1\n"
    copy = _FakeCompiled(_digest(text))
    copy.__file__ = "/x/_controller_native.py"
    (impl, _), ns = _choose_with(monkeypatch, tmp_path, copy, text)
    assert impl == native.IMPL_PYTHON
    assert ns["VfoController"] == "python VfoController"


def test_choose_without_a_build(monkeypatch, tmp_path):
    monkeypatch.delenv(native.PURE_ENV, raising=False)

    def missing(name):
        raise ImportError(name)

    python = _python_module(tmp_path, "x = 1\n")
    monkeypatch.setattr(native.importlib, "import_module", missing)
    mod, impl, why = native.choose(python)
    assert impl == native.IMPL_PYTHON and "not compiled" in why
    assert mod is python
