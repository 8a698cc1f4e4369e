"""The VFO controller to use: the mypyc-compiled copy of controller.py when it was built from
the current source, else controller.py as Python (see vfo_rt/core/native.py). Import the
controller's classes from here, never from controller.py: the two copies' classes differ.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vfo_rt.core import controller as _python
from vfo_rt.core.native import choose

__all__ = [
    "IMPLEMENTATION",
    "IMPLEMENTATION_NOTE",
    "ControllerConfig",
    "Limits",
    "Status",
    "VfoController",
    "scale_to_limits",
]

_chosen, IMPLEMENTATION, IMPLEMENTATION_NOTE = choose(_python)

if TYPE_CHECKING:  # both copies are the same source: type-check against the Python one
    from vfo_rt.core.controller import (
        ControllerConfig,
        Limits,
        Status,
        VfoController,
        scale_to_limits,
    )
else:
    ControllerConfig = _chosen.ControllerConfig
    Limits = _chosen.Limits
    Status = _chosen.Status
    VfoController = _chosen.VfoController
    scale_to_limits = _chosen.scale_to_limits
