"""Choose the compiled VFO controller when it was built from the current source.

`setup.py` copies `controller.py` to `_controller_native.py`, appends the source's SHA-256 and
compiles the copy with mypyc (plain Python in, a C extension out; no second implementation to
keep in step). `vfo_rt.core.vfo` calls `choose()` at import: the compiled module is taken only
when its digest matches the source on disk, so an edited or checked-out controller.py is never
shadowed by an old build (it runs as Python and warns until rebuilt).

`VFO_RT_PURE_PYTHON=1` skips the compiled copy, at build time and at run time.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import os
import warnings
from pathlib import Path
from types import ModuleType

NATIVE_MODULE = "vfo_rt.core._controller_native"
PURE_ENV = "VFO_RT_PURE_PYTHON"
DIGEST_NAME = "SOURCE_SHA256"

IMPL_NATIVE = "mypyc"
IMPL_PYTHON = "python"


def source_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def pure_requested() -> bool:
    return os.environ.get(PURE_ENV, "").strip() not in ("", "0")


def choose(python: ModuleType) -> tuple[ModuleType, str, str]:
    """The controller module to use: the compiled copy if it is current, else `python`
    (controller.py itself). Returns (module, implementation, why); the last two are for
    `vfo-rt --version` and the benchmarks."""
    if pure_requested():
        return python, IMPL_PYTHON, f"{PURE_ENV} is set"
    try:
        mod = importlib.import_module(NATIVE_MODULE)
    except ImportError:
        return python, IMPL_PYTHON, ("not compiled (pip install builds it when mypy and a C "
                                     "compiler are there)")
    mod_file = str(getattr(mod, "__file__", ""))
    if not mod_file.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)):
        # The generated .py copy without its extension: nothing is gained by using it.
        return python, IMPL_PYTHON, "not compiled"
    source = python.__file__
    if source is None or getattr(mod, DIGEST_NAME, None) != source_digest(source):
        why = "the compiled controller is older than controller.py; rebuild: pip install -e ."
        warnings.warn(f"vfo-rt: running the Python controller: {why}", RuntimeWarning,
                      stacklevel=3)
        return python, IMPL_PYTHON, why
    return mod, IMPL_NATIVE, "built from the current controller.py"


def load_python_controller() -> ModuleType:
    """controller.py as Python whatever was built: the reference the compiled controller is
    tested and benchmarked against."""
    return importlib.import_module("vfo_rt.core.controller")
