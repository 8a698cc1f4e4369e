"""The compiled controller switched off at run time (VFO_RT_PURE_PYTHON=1), in a child process."""

from __future__ import annotations

import os
import subprocess
import sys


def test_pure_python_env_switches_the_compiled_controller_off():
    env = dict(os.environ, VFO_RT_PURE_PYTHON="1")
    out = subprocess.run(
        [sys.executable, "-c",
         "import vfo_rt.core.vfo as c; print(c.IMPLEMENTATION, c.VfoController.__module__)"],
        env=env, capture_output=True, text=True, timeout=60, check=True,
    ).stdout.split()
    assert out == ["python", "vfo_rt.core.controller"]
