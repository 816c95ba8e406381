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
"""Samples kept per node: 5 s of a 100 Hz IMU, far more than a round waits for its attitude (at
most the maximum age in message time, see EpochAssembler)."""

class AttitudeBuffer:
    """Recent attitude samples per mobile node, for lookups nearest in time.

    Bounded (`capacity` samples per node, the oldest dropped first) and tolerant of samples that
    arrive out of order. `nearest` only answers within `max_age_ns` of the asked time.
    """

    def __init__(self, max_age_ns: int = DEFAULT_ATTITUDE_MAX_AGE_NS,
                 capacity: int = DEFAULT_ATTITUDE_CAPACITY) -> None:
        if max_age_ns < 0 or capacity < 1:
            raise ValueError(f"need max_age_ns >= 0 and capacity >= 1, got {max_age_ns}, "
                             f"{capacity}")
        self.max_age_ns = int(max_age_ns)
        self.capacity = int(capacity)
        self._samples: dict[str, tuple[list[int], list[Angles]]] = {}
        """Node → (times, angles) of its samples in time order; a node is there once it has one
        (and never loses it: the oldest goes only when the capacity is passed). One entry per
        node: a fuser looks its nodes up tens of thousands of times a second."""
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
