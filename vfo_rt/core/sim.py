"""The offline simulator to use: the mypyc-compiled copies of simulation.py, plant.py and
unicycle.py when they were built from the current sources, else the Python modules.

setup.py compiles the three with the controller in one group (the copies call each other
natively), so the compiled simulator needs the compiled controller too: it is taken only when
`vfo_rt.core.vfo` took the compiled controller and every copy's digest matches its source.
Import `simulate` and the plants from here where speed matters (`vfo-rt evaluate`,
`vfo-rt simulate`); the numbers are the same either way.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import warnings
from types import ModuleType
from typing import TYPE_CHECKING

from vfo_rt.core import plant as _plant
from vfo_rt.core import simulation as _simulation
from vfo_rt.core import unicycle as _unicycle
from vfo_rt.core import vfo
from vfo_rt.core.native import DIGEST_NAME, IMPL_NATIVE, IMPL_PYTHON, pure_requested, source_digest

__all__ = ["IMPLEMENTATION", "IMPLEMENTATION_NOTE", "DiffDriveParams", "DiffDrivePlant",
           "IdealPlant", "simulate"]

_COPIES = (("vfo_rt.core._simulation_native", _simulation),
           ("vfo_rt.core._plant_native", _plant), ("vfo_rt.core._unicycle_native", _unicycle))


def choose(copies: tuple[tuple[str, ModuleType], ...] = _COPIES,
           controller_impl: str = vfo.IMPLEMENTATION,
           python: tuple[ModuleType, ModuleType] = (_simulation, _plant),
           ) -> tuple[ModuleType, ModuleType, str, str]:
    """(simulation module, plant module, implementation, why): the compiled copies (in
    `copies` order: simulation, plant, ...) if all are current, else `python`."""
    if pure_requested():
        return *python, IMPL_PYTHON, "VFO_RT_PURE_PYTHON is set"
    if controller_impl != IMPL_NATIVE:
        return *python, IMPL_PYTHON, "the controller runs as Python"
    mods = []
    for name, source_mod in copies:
        try:
            mod = importlib.import_module(name)
        except ImportError:
            return *python, IMPL_PYTHON, "simulator not compiled"
        if not str(getattr(mod, "__file__", "")).endswith(
                tuple(importlib.machinery.EXTENSION_SUFFIXES)):
            return *python, IMPL_PYTHON, "simulator not compiled"
        src = source_mod.__file__
        if src is None or getattr(mod, DIGEST_NAME, None) != source_digest(src):
            why = f"the compiled {name} is older than its source; rebuild: pip install -e ."
            warnings.warn(f"vfo-rt: running the Python simulator: {why}", RuntimeWarning,
                          stacklevel=2)
            return *python, IMPL_PYTHON, why
        mods.append(mod)
    return mods[0], mods[1], IMPL_NATIVE, "built from the current sources"


_sim, _plants, IMPLEMENTATION, IMPLEMENTATION_NOTE = choose()

if TYPE_CHECKING:
    from vfo_rt.core.plant import DiffDriveParams, DiffDrivePlant, IdealPlant
    from vfo_rt.core.simulation import simulate
else:
    simulate = _sim.simulate
    DiffDriveParams = _plants.DiffDriveParams
    DiffDrivePlant = _plants.DiffDrivePlant
    IdealPlant = _plants.IdealPlant
