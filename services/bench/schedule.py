"""When the pipeline benchmark's load generator publishes what: pure integer-nanosecond maths,
shared by the generator (which keeps to it) and the analysis (which needs each node's attitude
times to split an estimate's latency into the wait for attitude and the processing after it).

Formation k's beacon round r is read at `start + r·P + k·P // K` (P = 1/rate): the K formations'
rounds are spread evenly over the period, not sent in bursts. Node j (= k·M + m, M nodes per
formation) reports attitude at `start + s·Q + φ_j` (Q = 1/imu-rate), with φ_j = frac(j·g)·Q for
the golden ratio's fraction g: the IMUs run independently of the radios and of each other, yet
their phases fill the period without clusters.

A round of formation k at time t waits, by the fuser's deterministic design, for every node's
first attitude sample at or after t (shared/tracking/assembler.py, EpochAssembler): `attitude_wait_ns`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

GOLDEN_FRACTION = 0.6180339887498949

Ints = NDArray[np.int64]


def _ceil_div(a: Ints, b: int) -> Ints:
    return -(-a // b)


@dataclass(frozen=True)
class Schedule:
    start_ns: int
    formations: int
    rate_hz: float
    imu_rate_hz: float
    nodes_per_formation: int = 2

    def __post_init__(self) -> None:
        if self.formations < 1 or self.nodes_per_formation < 1:
            raise ValueError("a schedule needs at least one formation of at least one node")
        if not (self.rate_hz > 0 and self.imu_rate_hz > 0):
            raise ValueError(f"rates must be > 0 Hz, got {self.rate_hz}, {self.imu_rate_hz}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    @property
    def imu_period_ns(self) -> int:
        return round(1e9 / self.imu_rate_hz)

    @cached_property
    def rss_phase_ns(self) -> Ints:
        """(K,) offset of formation k's rounds within the period; increasing in k."""
        return np.arange(self.formations, dtype=np.int64) * self.period_ns // self.formations

    @cached_property
    def attitude_phase_ns(self) -> Ints:
        """(K, M) offset of each node's attitude samples within the IMU period."""
        j = np.arange(self.formations * self.nodes_per_formation, dtype=np.float64)
        phase = np.floor((j * GOLDEN_FRACTION) % 1.0 * self.imu_period_ns).astype(np.int64)
        return phase.reshape(self.formations, self.nodes_per_formation)

    def round_time_ns(self, k: ArrayLike, r: ArrayLike) -> Ints:
        """When formation k's round r is read."""
        return self.start_ns + np.asarray(r, np.int64) * self.period_ns + self.rss_phase_ns[k]

    def attitude_time_ns(self, s: ArrayLike) -> Ints:
        """(K, M) when every node's attitude sample s is read."""
        return self.start_ns + np.asarray(s, np.int64) * self.imu_period_ns + self.attitude_phase_ns

    def round_index(self, k: ArrayLike, t_ns: ArrayLike) -> Ints:
        """The round number of formation k read at t_ns; -1 where t_ns is no round of k."""
        offset = np.asarray(t_ns, np.int64) - self.start_ns - self.rss_phase_ns[k]
        r = offset // self.period_ns
        return np.where((offset >= 0) & (offset % self.period_ns == 0), r, -1)

    def _first_round_at_or_after(self, t_ns: int) -> Ints:
        """(K,) each formation's first round read at or after t_ns."""
        return np.maximum(_ceil_div(t_ns - self.start_ns - self.rss_phase_ns, self.period_ns), 0)

    def _round_counts(self, begin_ns: int, end_ns: int) -> tuple[Ints, Ints]:
        first = self._first_round_at_or_after(begin_ns)
        return first, np.maximum(self._first_round_at_or_after(end_ns) - first, 0)

    def rounds_between(self, begin_ns: int, end_ns: int) -> int:
        """How many rounds (of all formations) are read in [begin_ns, end_ns)."""
        return int(self._round_counts(begin_ns, end_ns)[1].sum())

    def rounds_in(self, begin_ns: int, end_ns: int) -> tuple[Ints, Ints]:
        """(formation k, round r) of every round read in [begin_ns, end_ns), by formation."""
        first, count = self._round_counts(begin_ns, end_ns)
        k = np.repeat(np.arange(self.formations), count)
        within = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        return k, np.repeat(first, count) + within

    def attitude_wait_ns(self, k: ArrayLike, t_ns: ArrayLike) -> Ints:
        """For rounds of formations k at times t_ns: how long after t the last of the
        formation's nodes reads its first attitude sample at or after t."""
        k = np.asarray(k, np.intp)
        t = np.asarray(t_ns, np.int64)[..., None]
        phase = self.attitude_phase_ns[k]
        s = np.maximum(_ceil_div(t - self.start_ns - phase, self.imu_period_ns), 0)
        first = self.start_ns + s * self.imu_period_ns + phase
        return (first - t).max(axis=-1)


def measured_window(start_ns: int, warmup_s: float, duration_s: float) -> tuple[int, int]:
    """[begin, end) of the measured window: `duration_s` after `warmup_s` from the start."""
    begin = start_ns + round(warmup_s * 1e9)
    return begin, begin + round(duration_s * 1e9)
