"""Attitude samples of the mobile nodes, kept for lookups nearest in time (the rule an epoch's
attitude follows is EpochAssembler's, shared/tracking/assembler.py)."""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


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
        self._times: dict[str, list[int]] = {}
        self._values: dict[str, list[tuple[float, float, float]]] = {}
        self.rejected = 0
        """Samples with a non-finite angle, dropped."""

    def add(self, node: str, t_ns: int, roll: float, pitch: float, yaw: float) -> None:
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw)):
            self.rejected += 1
            return
        times = self._times.get(node)
        if times is None:
            times = self._times[node] = []
            self._values[node] = []
        values = self._values[node]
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
        return bool(self._times.get(node))

    def has_sample_from(self, node: str, t_ns: int) -> bool:
        """Whether a sample of `node` at or after t_ns has arrived: then, the node's samples
        arriving in time order, both samples bracketing t_ns are in the buffer."""
        times = self._times.get(node)
        return bool(times) and times[-1] >= t_ns

    def reported_from(self, nodes: Iterable[str], t_ns: int) -> bool:
        """Whether every node of `nodes` that has an IMU (has delivered a sample) has delivered
        one at or after t_ns (`has_sample_from` of each)."""
        for node in nodes:
            times = self._times.get(node)
            if times and times[-1] < t_ns:
                return False
        return True

    def knows_any(self, nodes: Iterable[str]) -> bool:
        return any(self._times.get(node) for node in nodes)

    def nearest(self, node: str, t_ns: int) -> tuple[Array, int] | None:
        """(roll, pitch, yaw) of the sample nearest to t_ns among the two that bracket it (the
        latest before t_ns and the first at or after it) and its age |t − t_sample|, or None
        when neither is within the maximum age. A tie goes to the earlier sample."""
        found = self.nearest_value(node, t_ns)
        return None if found is None else (np.array(found[0]), found[1])

    def nearest_value(self, node: str, t_ns: int
                      ) -> tuple[tuple[float, float, float], int] | None:
        """`nearest`, the angles as a tuple."""
        times = self._times.get(node)
        if not times:
            return None
        at = bisect.bisect_left(times, t_ns)
        if at == len(times):
            i, age = at - 1, t_ns - times[at - 1]
        elif at == 0:
            i, age = 0, times[0] - t_ns
        else:  # a tie goes to the earlier sample
            before, after = t_ns - times[at - 1], times[at] - t_ns
            i, age = (at - 1, before) if before <= after else (at, after)
        if age > self.max_age_ns:
            return None
        return self._values[node][i], age
