"""Attitude samples of the mobile nodes, kept for lookups nearest in time (the rule an epoch's
attitude follows is EpochAssembler's, shared/tracking/assembler.py)."""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Angles = tuple[float, float, float]
"""(roll, pitch, yaw) in radians."""


DEFAULT_ATTITUDE_MAX_AGE_NS = 500_000_000
"""An attitude sample further than 0.5 s from an epoch is stale: a walker turns about 45° in
0.5 s at most, which moves a node 0.5 m from the host by 0.4 m — the most we tolerate."""

DEFAULT_ATTITUDE_CAPACITY = 512
"""Samples kept per node at most: 5 s of a 100 Hz IMU."""

DEFAULT_ATTITUDE_LAG_NS = 5_000_000_000
"""How far a round's time may lag its nodes' newest attitude samples and still find the samples
that bracket it: samples older than this (plus the maximum age) behind a node's newest are
dropped. A round waits for its attitude at most the maximum age in message time (see
EpochAssembler), and readings reach a fuser within a second of their attitude; 5 s is what 512
samples of a 100 Hz IMU held. By time rather than by count alone: 512 samples of a 10 Hz IMU are
51 s, which a fuser of a thousand formations held for no use (97 MB at 500 formations, the
memory that grew for the first minute of every run)."""

class AttitudeBuffer:
    """Recent attitude samples per mobile node, for lookups nearest in time.

    Bounded (`capacity` samples per node, the oldest dropped first; with `lag_ns`, the samples
    more than `lag_ns` + `max_age_ns` older than the node's newest dropped too) and tolerant of
    samples that arrive out of order. `nearest` only answers within `max_age_ns` of the asked
    time. `lag_ns` None keeps every sample up to the capacity (an offline pass that looks up
    any time of a recording).
    """

    def __init__(self, max_age_ns: int = DEFAULT_ATTITUDE_MAX_AGE_NS,
                 capacity: int = DEFAULT_ATTITUDE_CAPACITY,
                 lag_ns: int | None = DEFAULT_ATTITUDE_LAG_NS) -> None:
        if max_age_ns < 0 or capacity < 1 or (lag_ns is not None and lag_ns < 0):
            raise ValueError(f"need max_age_ns >= 0, capacity >= 1 and lag_ns >= 0 or None, got "
                             f"{max_age_ns}, {capacity}, {lag_ns}")
        self.max_age_ns = int(max_age_ns)
        self.capacity = int(capacity)
        self._keep_ns = None if lag_ns is None else int(lag_ns) + self.max_age_ns
        """Samples this far behind a node's newest are dropped, a quarter of it at a time (one
        deletion per node every so often, not one per sample)."""
        self._samples: dict[str, tuple[list[int], list[Angles]]] = {}
        """Node → (times, angles) of its samples in time order; a node is there once it has one
        (and never loses its newest). One entry per node: a fuser looks its nodes up tens of
        thousands of times a second."""
        self.rejected = 0
        """Samples with a non-finite angle, dropped."""

    def add(self, node: str, t_ns: int, roll: float, pitch: float, yaw: float) -> None:
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw)):
            self.rejected += 1
            return
        samples = self._samples.get(node)
        if samples is None:
            samples = self._samples[node] = ([], [])
        times, values = samples
        t_ns = int(t_ns)
        value = (float(roll), float(pitch), float(yaw))
        if not times or t_ns >= times[-1]:  # the usual case: samples arrive in time order
            times.append(t_ns)
            values.append(value)
        else:
            at = bisect.bisect_right(times, t_ns)
            times.insert(at, t_ns)
            values.insert(at, value)
        if len(times) > self.capacity:
            del times[0], values[0]
        keep_ns = self._keep_ns
        if keep_ns is not None and times[-1] - times[0] > keep_ns + (keep_ns >> 2):
            cut = bisect.bisect_left(times, times[-1] - keep_ns)
            del times[:cut], values[:cut]

    def knows(self, node: str) -> bool:
        return node in self._samples

    def has_sample_from(self, node: str, t_ns: int) -> bool:
        """Whether a sample of `node` at or after t_ns has arrived: then, the node's samples
        arriving in time order, both samples bracketing t_ns are in the buffer."""
        samples = self._samples.get(node)
        return samples is not None and samples[0][-1] >= t_ns

    def reported_from(self, nodes: Iterable[str], t_ns: int) -> bool:
        """Whether every node of `nodes` that has an IMU (has delivered a sample) has delivered
        one at or after t_ns (`has_sample_from` of each)."""
        get = self._samples.get
        for node in nodes:
            samples = get(node)
            if samples is not None and samples[0][-1] < t_ns:
                return False
        return True

    def nearest(self, node: str, t_ns: int) -> tuple[Array, int] | None:
        """(roll, pitch, yaw) of the sample nearest to t_ns among the two that bracket it (the
        latest before t_ns and the first at or after it) and its age |t − t_sample|, or None
        when neither is within the maximum age. A tie goes to the earlier sample."""
        found = self.nearest_value(node, t_ns)
        return None if found is None else (np.array(found[0]), found[1])

    def nearest_value(self, node: str, t_ns: int) -> tuple[Angles, int] | None:
        """`nearest`, the angles as a tuple."""
        found = self.nearest_values((node,), t_ns)
        return None if found is None else found[0]

    def nearest_values(self, nodes: Iterable[str], t_ns: int
                       ) -> list[tuple[Angles, int] | None] | None:
        """`nearest_value` of each node, in one call per epoch (a fuser makes thousands a
        second); None when no node of `nodes` has a sample."""
        get, max_age_ns, bisect_left = self._samples.get, self.max_age_ns, bisect.bisect_left
        found: list[tuple[Angles, int] | None] = []
        known = False
        for node in nodes:
            samples = get(node)
            if samples is None:
                found.append(None)
                continue
            known = True
            times = samples[0]
            at = bisect_left(times, t_ns)
            if at == len(times):
                i, age = at - 1, t_ns - times[at - 1]
            elif at == 0:
                i, age = 0, times[0] - t_ns
            else:  # a tie goes to the earlier sample
                before, after = t_ns - times[at - 1], times[at] - t_ns
                i, age = (at - 1, before) if before <= after else (at, after)
            found.append(None if age > max_age_ns else (samples[1][i], age))
        return found if known else None
