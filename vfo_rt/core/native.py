"""Choose the compiled VFO controller when it was built from the current source.

`setup.py` copies `controller.py` to `_controller_native.py`, appends the source's SHA-256 and
compiles the copy with mypyc (plain Python in, a C extension out; no second implementation to
keep in step). `controller.py` then calls `adopt()` at import: the compiled classes replace
the Python ones only when the digest matches the source on disk, so an edited or checked-out
controller.py is never shadowed by an old build (it runs as Python and warns until rebuilt).

`VFO_RT_PURE_PYTHON=1` skips the compiled copy, at build time and at run time.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import importlib.util
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

NATIVE_MODULE = "vfo_rt.core._controller_native"
PURE_ENV = "VFO_RT_PURE_PYTHON"
DIGEST_NAME = "SOURCE_SHA256"

IMPL_NATIVE = "mypyc"
IMPL_PYTHON = "python"


def source_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def pure_requested() -> bool:
    return os.environ.get(PURE_ENV, "").strip() not in ("", "0")


def adopt(namespace: dict[str, Any], names: tuple[str, ...]) -> tuple[str, str]:
    """Replace `names` in `namespace` (controller.py's globals) by the compiled ones if they
    are current. Returns (implementation, why) for `vfo-rt --version` and the benchmarks."""
    if pure_requested():
        return IMPL_PYTHON, f"{PURE_ENV} is set"
    try:
        mod = importlib.import_module(NATIVE_MODULE)
    except ImportError:
        return IMPL_PYTHON, "not compiled (pip install builds it when mypy and a C compiler are there)"
    mod_file = str(getattr(mod, "__file__", ""))
    if not mod_file.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)):
        # The generated .py copy without its extension: nothing is gained by using it.
        return IMPL_PYTHON, "not compiled"
    if getattr(mod, DIGEST_NAME, None) != source_digest(namespace["__file__"]):
        why = "the compiled controller is older than controller.py; rebuild: pip install -e ."
        warnings.warn(f"vfo-rt: running the Python controller: {why}", RuntimeWarning,
                      stacklevel=3)
        return IMPL_PYTHON, why
    for name in names:
        namespace[name] = getattr(mod, name)
    return IMPL_NATIVE, "built from the current controller.py"


def load_python_controller() -> ModuleType:
    """controller.py as Python whatever was built, under another name (which skips adopt()):
    the reference the compiled controller is tested and benchmarked against."""
    name = "vfo_rt_controller_python"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("controller.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod
