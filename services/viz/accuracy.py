"""How far estimates are from the ground truth, for the viewer and the `cofuse up` status.

Simulated coordinators publish GroundTruth once per beacon period, stamped with the beacon time;
estimates are stamped with the time of the RSS batches they fused, which ingest takes a few
milliseconds later. So an estimate is compared with the truth sample nearest in time, moved on by
that sample's velocity over the gap (exact for the simulator's constant-speed walks), and only
when the gap is small: an estimate with no truth near it has no error rather than a wrong one.
No transport and no Rerun here.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from cofuse.shared.messages import Estimate, GroundTruth

NS = 1_000_000_000
MAX_TRUTH_GAP_NS = 250_000_000
"""An estimate more than 0.25 s (2.5 beacon periods) from every truth sample is not scored."""
TRUTH_HISTORY = 64
"""Truth samples kept per formation: 6.4 s at 10 Hz, far more than the fuser's latency."""
WARMUP_NS = 3 * NS
"""The mean error leaves out each formation's first 3 s of estimates, while the filter converges
from its first fix (the acceptance criterion of issue 4)."""


class TruthHistory:
    """The recent ground truth of one formation."""

    def __init__(self, capacity: int = TRUTH_HISTORY) -> None:
        self._times: deque[int] = deque(maxlen=capacity)
        self._samples: deque[GroundTruth] = deque(maxlen=capacity)

    def add(self, truth: GroundTruth) -> None:
        if self._times and truth.t_ns <= self._times[-1]:
            return  # out of order or repeated: the history only moves forward
        self._times.append(truth.t_ns)
        self._samples.append(truth)

    def position_at(self, t_ns: int, max_gap_ns: int = MAX_TRUTH_GAP_NS) -> np.ndarray | None:
        """The true host position at `t_ns`, or None when no sample is within `max_gap_ns`."""
        if not self._times:
            return None
        times = list(self._times)
        at = bisect.bisect_left(times, t_ns)
        nearest = min((i for i in (at - 1, at) if 0 <= i < len(times)),
                      key=lambda i: abs(times[i] - t_ns))
        gap = t_ns - times[nearest]
        if abs(gap) > max_gap_ns:
            return None
        sample = self._samples[nearest]
        return np.asarray(sample.position) + np.asarray(sample.velocity) * (gap / NS)


def position_error(estimate: Estimate, truth: TruthHistory) -> float | None:
    """Euclidean distance between the estimated and the true host position (SPEC §2's metric)."""
    true_position = truth.position_at(estimate.t_ns)
    if true_position is None or len(true_position) != len(estimate.position):
        return None
    return float(np.linalg.norm(np.asarray(estimate.position) - true_position))


@dataclass
class FormationAccuracy:
    """Estimate rate and error of one formation over a run, in message time."""

    estimates: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    current_error: float | None = None
    scored: int = 0
    error_sum: float = 0.0
    _recent: deque[int] = field(default_factory=lambda: deque(maxlen=50))

    def add(self, t_ns: int, error: float | None) -> None:
        self.estimates += 1
        if self.first_t_ns is None:
            self.first_t_ns = t_ns
        self.last_t_ns = t_ns if self.last_t_ns is None else max(self.last_t_ns, t_ns)
        self._recent.append(t_ns)
        self.current_error = error
        if error is not None and t_ns - self.first_t_ns >= WARMUP_NS:
            self.scored += 1
            self.error_sum += error

    @property
    def rate_hz(self) -> float | None:
        """Estimates per second from the first to the last (None before two estimates)."""
        if self.estimates < 2 or self.last_t_ns == self.first_t_ns:
            return None
        return (self.estimates - 1) * NS / (self.last_t_ns - self.first_t_ns)

    @property
    def recent_rate_hz(self) -> float | None:
        """Estimates per second over the last 50 (what the live status shows)."""
        recent = self._recent
        if len(recent) < 2 or recent[-1] == recent[0]:
            return None
        return (len(recent) - 1) * NS / (recent[-1] - recent[0])

    @property
    def mean_error(self) -> float | None:
        """Mean host-position error after the first WARMUP_NS (None until one is scored)."""
        return self.error_sum / self.scored if self.scored else None

    def summary(self) -> dict[str, float | int | None]:
        def rounded(value: float | None) -> float | None:
            return None if value is None or not math.isfinite(value) else round(value, 4)
        duration = (None if self.first_t_ns is None or self.last_t_ns is None
                    else (self.last_t_ns - self.first_t_ns) / NS)
        return {"estimates": self.estimates, "duration_s": rounded(duration),
                "rate_hz": rounded(self.rate_hz), "scored": self.scored,
                "mean_error_m": rounded(self.mean_error)}
