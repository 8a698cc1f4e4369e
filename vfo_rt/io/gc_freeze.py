"""A fixed-rate loop's garbage collection: the objects made before the loop are frozen out of
the cyclic collector's walks while it runs (the service's loop and vfo-sim's)."""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def start_up_objects_frozen(collect: bool = True) -> Iterator[None]:
    """While the loop runs, the objects made before it (pymavlink's dialect, the mission and
    its prediction: ~40,000) are kept out of the cyclic collector's walks (gc.freeze): a full
    collection over them takes ~10 ms, a whole period at 100 Hz, and would fall on a tick.
    collect: collect first (~10 ms), so that no garbage is kept. What the loop allocates is
    still collected as usual; on return the frozen objects are handed back."""
    if not gc.isenabled():
        yield
        return
    if collect:
        gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
