"""Test layout: tests/unit is sans-IO (no child process, no socket, no sleep) and runs in
seconds with `-m "not e2e"`; everything under tests/e2e (real processes, sockets, ptys, wall
time) is marked `e2e` here, so no file has to say so itself."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

E2E_DIR = Path(__file__).resolve().parent / "e2e"
REQUIRE_SITL = "VFO_RT_REQUIRE_ARDUPILOT"  # CI sets it where ../shared/ardupilot is there


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if Path(str(item.path)).resolve().is_relative_to(E2E_DIR):
            item.add_marker(pytest.mark.e2e)
    if os.environ.get(REQUIRE_SITL, "").strip() not in ("", "0"):
        # A skipped real-autopilot test is not a pass: where the SITL must run, say why it can't.
        from vfo_rt.testing import ardupilot

        if (why := ardupilot.skip_reason()) is not None:
            raise pytest.UsageError(f"{REQUIRE_SITL} is set, but {why}")
