"""Keep CPython's full garbage collections out of the control loop.

CPython's cyclic collector runs generation 2 (every tracked container object) now and then,
triggered by allocations. Its pause grows with the heap, not with the garbage: measured on the
2-core AMD EPYC (family 26) of 2026-12-25, a full collection took **45-65 ms** in an evaluation
process (about 123 000 tracked objects: the simulator's towns, rasters and the imported
modules) and **320 ms** in a process holding the whole DGP pipeline (about 370 000: torch,
ONNX Runtime, numba, scipy and the models). Against a 100 ms control deadline one such pause
while a control is on its way is a deadline miss (a fail-safe brake), at random steps.

:func:`settle_heap` collects once and then **freezes** what is alive (:func:`gc.freeze`: those
objects move to a permanent generation the collector no longer visits). Called after start-up
(models loaded and warmed, towns built), the later collections only walk what was allocated
since: in the same evaluation process 568 tracked objects per episode, a full collection
0.3 ms instead of 74 ms. Frozen objects are still freed when their reference count drops to
zero; only *cyclic* garbage among them would never be collected, so freeze only what lives
for the whole process (loaded models, module state, caches), never one episode's or one
request's objects.
"""

from __future__ import annotations

import gc
import logging
import time

__all__ = ["settle_heap"]

log = logging.getLogger("dgp.runtime.heap")


def settle_heap(what: str = "process") -> int:
    """Collect all generations, then freeze every object alive (module docstring); returns how
    many objects are now frozen in all. ``what`` names the caller in the debug log line."""
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.debug("%s: heap settled, %d objects frozen (%.1f ms)", what, frozen, (time.perf_counter() - t0) * 1e3)
    return frozen
