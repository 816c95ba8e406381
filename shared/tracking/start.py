"""Starting a track, and telling when it has gone wrong.

A track starts (and restarts) from a position fix computed on enough readings, never from one
reading: one reading says only "near this anchor", which put a real BLE track 17 m from the
truth for 30 s. `StartPool` collects the readings of the epochs before a start — pooled over a
short window when receivers report one at a time — until at least `MIN_ANCHORS` distinct anchors
were heard; `fix` is then the non-linear least-squares multilateration of shared/baselines.py on
the pooled means, with a covariance from its Jacobian (Gauss-Newton, bounded to [1, 5] m per
axis so that neither a lucky geometry nor a degenerate one decides the first updates).

`ConsistencyMonitor` watches the innovations: a filter that is right sees normalised innovation
squared (NIS) values distributed χ² with as many degrees of freedom as readings; a track that
locked onto a wrong place, or a model that no longer fits, sees far larger ones for as long as
it stays wrong. When the NIS summed over a window exceeds the χ² quantile of its summed degrees
of freedom at `probability`, the track re-initialises from a fresh fix (counted, and flagged in
the estimate). The window spans seconds so that a burst of multipath does not trigger it.
"""

from __future__ import annotations

import math
from collections import deque
from functools import lru_cache

import numpy as np
from cofuse.shared.baselines import link_distances, multilaterate
from cofuse.shared.ekf import RssMeasurementModel
from cofuse.shared.geometry import FloorOutline
from numpy.typing import NDArray
from scipy.stats import chi2

Array = NDArray[np.float64]

MIN_ANCHORS = 3
"""The fewest distinct anchors that fix a position in 2D (three circles); in 3D the fix of three
is ambiguous in height but bounded by the search box, and the filter resolves it."""

DEFAULT_START_WINDOW_NS = 2_000_000_000
"""Readings older than this are not pooled for a fix: a walker moves about 1 m in 2 s, the fix's
own error at typical RSS noise."""

DEFAULT_CONSISTENCY_WINDOW_NS = 3_000_000_000
DEFAULT_CONSISTENCY_PROBABILITY = 0.9999
"""Re-initialise when the innovations of the last 3 s are beyond the 99.99 % χ² quantile: a
consistent filter does this once in 10 000 windows, a track stuck metres away within a window."""

START_POSITION_STD_M = (1.0, 5.0)
START_VELOCITY_STD = 1.0
"""A walker's speed is up to about 1.5 m/s; the fix says nothing about it."""


class StartPool:
    """Readings of the epochs before a (re)start, until they hold `min_anchors` distinct anchors
    within `window_ns` of the newest."""

    def __init__(self, window_ns: int = DEFAULT_START_WINDOW_NS, min_anchors: int = MIN_ANCHORS
                 ) -> None:
        self.window_ns = int(window_ns)
        self.min_anchors = int(min_anchors)
        self._epochs: deque[tuple[int, Array, Array]] = deque()

    def add(self, t_ns: int, z: Array, count: Array | None) -> None:
        heard = np.isfinite(z)
        weight = np.where(heard, 1.0 if count is None else count, 0.0)
        self._epochs.append((int(t_ns), np.where(heard, z, 0.0) * weight, weight))
        while self._epochs and self._epochs[0][0] < t_ns - self.window_ns:
            self._epochs.popleft()

    def clear(self) -> None:
        self._epochs.clear()

    def pooled(self) -> Array:
        """(M, N) mean RSS per link over the pooled epochs (weighted by their counts)."""
        total = sum(e[1] for e in self._epochs)
        weight = sum(e[2] for e in self._epochs)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(weight > 0, total / np.maximum(weight, 1e-300), np.nan)

    @property
    def readings(self) -> int:
        return int(sum(e[2].sum() for e in self._epochs))

    @property
    def ready(self) -> bool:
        if not self._epochs:
            return False
        return int(np.count_nonzero(self.pooled_anchors())) >= self.min_anchors

    def pooled_anchors(self) -> NDArray[np.bool_]:
        return sum(e[2] for e in self._epochs).sum(axis=0) > 0


def fix(z: Array, offsets_world: Array, measurement: RssMeasurementModel,
        outline: FloorOutline | None = None) -> tuple[Array, Array]:
    """(x0 (S,), P0 (S, S)) of a track started at the multilateration fix of readings z (M, N)."""
    rn = measurement.rn_positions
    D = rn.shape[1]
    height_delta = getattr(measurement, "height_delta", None)
    host = multilaterate(z, rn, offsets_world, measurement.path_loss, measurement.bias,
                         height_delta, outline)
    mask = np.isfinite(z)
    nodes = host[None, :] + offsets_world
    delta = nodes[:, None, :] - rn[None, :, :]
    d = np.maximum(link_distances(host, offsets_world, rn, height_delta), 1e-6)
    J = (measurement.path_loss.slope(d)[..., None] * delta / d[..., None])[mask]
    information = J.T @ J / measurement.sigma2
    low, high = START_POSITION_STD_M
    try:
        variances = np.diag(np.linalg.inv(information))
        std = np.clip(np.sqrt(np.where(variances > 0, variances, high ** 2)), low, high)
    except np.linalg.LinAlgError:
        std = np.full(D, high)
    x0 = np.concatenate([host, np.zeros(D)])
    P0 = np.diag(np.concatenate([std ** 2, np.full(D, START_VELOCITY_STD ** 2)]))
    return x0, P0


class ConsistencyMonitor:
    """NIS over a sliding window of message time; `inconsistent` once it is beyond the χ²
    quantile of its degrees of freedom."""

    def __init__(self, window_ns: int = DEFAULT_CONSISTENCY_WINDOW_NS,
                 probability: float | None = DEFAULT_CONSISTENCY_PROBABILITY) -> None:
        self.window_ns = int(window_ns)
        self.probability = probability
        self._entries: deque[tuple[int, float, int]] = deque()
        self._nis = 0.0
        self._dof = 0

    def reset(self) -> None:
        self._entries.clear()
        self._nis, self._dof = 0.0, 0

    def add(self, t_ns: int, nis: float, dof: int) -> bool:
        """Take one update's NIS; True when the window's innovations are inconsistent."""
        if self.probability is None or dof <= 0 or not math.isfinite(nis):
            return False
        self._entries.append((int(t_ns), float(nis), int(dof)))
        self._nis += nis
        self._dof += dof
        while self._entries[0][0] < t_ns - self.window_ns:
            _, old_nis, old_dof = self._entries.popleft()
            self._nis -= old_nis
            self._dof -= old_dof
        # A window only judges once it spans most of its length: a start's first updates are few.
        if self._entries[-1][0] - self._entries[0][0] < self.window_ns // 2:
            return False
        return self._nis > _quantile(self.probability, self._dof)


@lru_cache(maxsize=4096)
def _quantile(probability: float, dof: int) -> float:
    """χ² quantile, memoised: scipy's ppf costs tens of µs, more than the whole update."""
    return float(chi2.ppf(probability, dof))
