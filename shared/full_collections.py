"""Full garbage collections on a busy service's own schedule, not on the collector's.

A full (generation 2) collection walks every object the process keeps. On the collector's own
schedule — each time the objects that outlived two young collections have grown by a quarter —
it paused a loaded fuser for 20–32 ms, 7–8 times in 30 s at 500 formations, and the pipeline
benchmark's load generator as often for up to 30 ms, and freed nothing: their data hold no
reference cycles, which refcounting frees as soon as the last reference goes
(tests/unit/test_fuse_logic.py checks the fuser's). Each pause holds every round then waiting.

So a service whose hot loop calls `FullCollections.tick` keeps the young collections, which free
the few cycles there are (exceptions' tracebacks: some hundreds in 30 s, all young), and runs a
full collection itself every `period_s`: a cycle that outlives the young collections waits that
long to be freed, and the pause comes once in that period instead of every few seconds.
Measured with `cofuse bench pipeline --formations 500 --rate 10 --imu-rate 10` (docs/scaling.md).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

PERIOD_S = 600.0
NEVER = 1_000_000_000
"""A full-collection threshold never reached: it counts middle collections, a few a second."""


class FullCollections:
    """Created once the service's long-lived state is built: collects, freezes what exists (the
    modules, the configuration, the state kept for the process's life: out of every later
    collection's sight) and turns the collector's full collections off."""

    def __init__(self, period_s: float = PERIOD_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        gc.collect()
        gc.freeze()
        young, middle, _ = gc.get_threshold()
        gc.set_threshold(young, middle, NEVER)
        self.period_s = period_s
        self._next = clock() + period_s

    def tick(self, now: float) -> None:
        """Run the full collection if one is due (`now` on the constructor's clock)."""
        if now >= self._next:
            self._next = now + self.period_s
            gc.collect()
