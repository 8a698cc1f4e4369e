"""Test layout: tests/unit is sans-IO (no child process, no socket, no sleep) and runs in
seconds with `-m "not e2e"`; everything under tests/e2e (real processes, sockets, ptys, wall
time) is marked `e2e` here, so no file has to say so itself."""

from __future__ import annotations

from pathlib import Path

import pytest

E2E_DIR = Path(__file__).resolve().parent / "e2e"
# Tests kept in a unit file (whose contents others are editing) that start a child process
# all the same; marked e2e by name until they move. "file::test" as pytest names them.
E2E_IN_UNIT = {
    "test_native.py::test_pure_python_env_switches_the_compiled_controller_off",
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        path = Path(str(item.path)).resolve()
        name = f"{path.name}::{item.originalname if hasattr(item, 'originalname') else item.name}"
        if path.is_relative_to(E2E_DIR) or name in E2E_IN_UNIT:
            item.add_marker(pytest.mark.e2e)
