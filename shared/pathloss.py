"""Path-loss models (RSS as a function of distance) and their calibration fits.

Conventions follow SPEC §1: RSS in dBm, distances in metres, `RSS(d) = A − 10·n·log10(d/d0) + e`
with `e ~ N(0, σ²)`. Every model clips the distance to `d_min` before evaluating, because a track
passing within centimetres of a reference node would otherwise see an unbounded RSS and Jacobian.

The fit is a linear regression (A, n and the optional per-node offsets enter linearly), solved
with `scipy.optimize.least_squares` so that the same code serves the plain and the robust fit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.stats import norm

D_MIN = 0.1
"""Distance guard in metres: models evaluate max(d, D_MIN)."""

_LN10 = np.log(10.0)
_MAD_TO_SIGMA = 1.482602218505602  # 1 / Φ⁻¹(3/4): MAD of a Gaussian times this is its σ.

# Robust fit tuning, in units of the robust residual scale. Huber (1.345, 95 % Gaussian
# efficiency) gives a safe convex start; Tukey's bisquare then redescends so that readings
# several σ low (an obstructed link) stop pulling A down. With Huber alone, 10 % of samples
# attenuated by N(8, 5²) dB still bias A by about −0.45 dB; the bisquare stage cuts that to
# about −0.15 dB at the cost of ~10 % more variance on clean data.
_HUBER_K = 1.345
BISQUARE_C = 3.0
"""Tukey's constant: a residual beyond this many robust scales has no weight in the fit."""
_ROBUST_PASSES = 4
_TRUNCATED_VARIANCE = 1.0 - 2.0 * BISQUARE_C * norm.pdf(BISQUARE_C) / (2.0 * norm.cdf(BISQUARE_C)
                                                                       - 1.0)
"""The variance of a unit Gaussian cut at ±BISQUARE_C (0.973): what `_inlier_sigma` divides by."""


@runtime_checkable
class PathLossModel(Protocol):
    """What the filter and the bounds need from a path-loss model.

    `slope(d)` is the derivative of `mean_rss` with respect to d. Where the guard clips
    (d < d_min) the model is flat, so the slope is 0 there: the Jacobian is then the exact
    derivative of the guarded h, and a reading taken on top of a reference node carries no
    (spurious) direction information.
    """

    sigma: float
    d_min: float

    def mean_rss(self, d: NDArray[np.float64]) -> NDArray[np.float64]: ...

    def slope(self, d: NDArray[np.float64]) -> NDArray[np.float64]: ...


@dataclass(frozen=True)
class LogDistance:
    """Log-distance model `RSS = A − 10 n log10(d/d0)` with Gaussian noise of std `sigma` dB."""

    A: float
    n: float
    sigma: float
    d0: float = 1.0
    d_min: float = D_MIN

    def __post_init__(self) -> None:
        _check_common(self.sigma, self.d_min)
        if not (np.isfinite(self.A) and np.isfinite(self.n)):
            raise ValueError(f"LogDistance needs finite A and n, got A={self.A}, n={self.n}")
        if not self.d0 > 0:
            raise ValueError(f"LogDistance d0 must be > 0 m, got {self.d0}")

    def mean_rss(self, d: ArrayLike) -> NDArray[np.float64]:
        dc = np.maximum(np.asarray(d, dtype=np.float64), self.d_min)
        return self.A - 10.0 * self.n * np.log10(dc / self.d0)

    def slope(self, d: ArrayLike) -> NDArray[np.float64]:
        d = np.asarray(d, dtype=np.float64)
        dc = np.maximum(d, self.d_min)
        return np.where(d >= self.d_min, -10.0 * self.n / (_LN10 * dc), 0.0)


@dataclass(frozen=True)
class IEEE802154:
    """IEEE 802.15.4 two-slope model: PL = 40.2 + 20 log10 d (d ≤ 8 m), 58.5 + 33 log10(d/8) beyond.

    RSS = pt_dbm − PL. The paper prints the far branch without the /8, which opens a 30 dB jump
    at 8 m; with it the branches meet within 0.25 dB (SPEC §1).
    """

    pt_dbm: float = -0.1
    sigma: float = 2.3662
    d_min: float = D_MIN

    BREAK_M = 8.0

    def __post_init__(self) -> None:
        _check_common(self.sigma, self.d_min)

    def mean_rss(self, d: ArrayLike) -> NDArray[np.float64]:
        dc = np.maximum(np.asarray(d, dtype=np.float64), self.d_min)
        near = 40.2 + 20.0 * np.log10(dc)
        far = 58.5 + 33.0 * np.log10(dc / self.BREAK_M)
        return self.pt_dbm - np.where(dc <= self.BREAK_M, near, far)

    def slope(self, d: ArrayLike) -> NDArray[np.float64]:
        d = np.asarray(d, dtype=np.float64)
        dc = np.maximum(d, self.d_min)
        exponent_db = np.where(dc <= self.BREAK_M, 20.0, 33.0)
        return np.where(d >= self.d_min, -exponent_db / (_LN10 * dc), 0.0)


def _check_common(sigma: float, d_min: float) -> None:
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"path-loss sigma must be a positive number of dB, got {sigma}")
    if not (np.isfinite(d_min) and d_min > 0):
        raise ValueError(f"path-loss d_min must be a positive number of metres, got {d_min}")


PAPER_LOG = LogDistance(A=-37.3420, n=1.9236, sigma=3.0130)
"""The paper's fitted log model (its §2)."""

PAPER_IEEE = IEEE802154()
"""The IEEE 802.15.4 model with the paper's Pt and σ."""


@dataclass(frozen=True)
class LogFit:
    """Result of `fit_log_distance`.

    `rx_offsets[j]` (per receiving RN) and `tx_offsets[i]` (per transmitting node) are added to the
    model's mean RSS of link (i, j); each set has mean zero over the indices that had samples
    (indices without samples get 0), so `model.A` stays the site-wide RSS at d0.
    `aic`/`bic` use the Gaussian log-likelihood of the residuals with their ML variance and count
    A, n, σ and the free offsets; they compare fits made on the same samples.
    """

    model: LogDistance
    rx_offsets: NDArray[np.float64] | None
    tx_offsets: NDArray[np.float64] | None
    residual_sigma: float
    n_samples: int
    max_range: float | None
    robust: bool
    aic: float
    bic: float


@dataclass(frozen=True)
class ModelScore:
    """How well one candidate model explains a set of samples (see `compare_models`)."""

    name: str
    residual_sigma: float
    bias: float
    aic: float
    bic: float


def fit_log_distance(
    d: ArrayLike,
    rss: ArrayLike,
    *,
    max_range: float | None = None,
    robust: bool = False,
    rx_index: ArrayLike | None = None,
    tx_index: ArrayLike | None = None,
    n_rx: int | None = None,
    n_tx: int | None = None,
    d0: float = 1.0,
    d_min: float = D_MIN,
) -> LogFit:
    """Fit A, n and σ (and optionally per-RN receive and per-node transmit offsets) to samples.

    Samples whose distance or RSS is not finite are dropped; a non-positive distance is an error.
    `max_range` keeps only samples with d ≤ max_range (the paper's "Log model (8.1 m)").
    `robust=True` replaces least squares by a Huber then Tukey-bisquare M-estimate, so obstructed
    (NLOS) calibration links do not bias the fit, and σ by the standard deviation of the
    residuals the bisquare kept (`_inlier_sigma`).
    """
    d = np.asarray(d, dtype=np.float64).ravel()
    rss = np.asarray(rss, dtype=np.float64).ravel()
    if d.shape != rss.shape:
        raise ValueError(f"d and rss must have the same length, got {d.size} and {rss.size}")
    keep = np.isfinite(d) & np.isfinite(rss)
    if np.any(d[keep] <= 0):
        raise ValueError("calibration distances must be > 0 m")
    if max_range is not None:
        if not max_range > 0:
            raise ValueError(f"max_range must be > 0 m, got {max_range}")
        keep &= d <= max_range
    rx = _index_array(rx_index, d.size, "rx_index")
    tx = _index_array(tx_index, d.size, "tx_index")
    d, rss = d[keep], rss[keep]
    log_d = np.log10(np.maximum(d, d_min) / d0)

    columns = [np.ones_like(d), -10.0 * log_d]
    rx_fit = tx_fit = None
    if rx is not None:
        rx_fit = _OffsetDesign(rx[keep], n_rx, "rx")
        columns.extend(rx_fit.columns.T)
    if tx is not None:
        tx_fit = _OffsetDesign(tx[keep], n_tx, "tx")
        columns.extend(tx_fit.columns.T)
    X = np.column_stack(columns)
    n_params = X.shape[1]
    if d.size <= n_params or np.ptp(log_d) == 0:
        raise ValueError(
            f"need more than {n_params} samples at two or more distances to fit, got {d.size}"
        )

    p = np.linalg.lstsq(X, rss, rcond=None)[0]
    if robust:
        for loss, k in [("huber", _HUBER_K)] + [(_bisquare, BISQUARE_C)] * _ROBUST_PASSES:
            scale = _mad_sigma(rss - X @ p)
            p = least_squares(
                lambda p: X @ p - rss, p, jac=lambda p: X, loss=loss, f_scale=k * scale
            ).x
    residual = rss - X @ p
    if robust:
        sigma = _inlier_sigma(residual, n_params)
    else:
        sigma = float(np.sqrt(residual @ residual / (d.size - n_params)))

    aic, bic = _information_criteria(residual, n_params + 1)
    model = LogDistance(A=float(p[0]), n=float(p[1]), sigma=sigma, d0=d0, d_min=d_min)
    offset_params = p[2:]
    rx_offsets = tx_offsets = None
    if rx_fit is not None:
        rx_offsets, offset_params = rx_fit.expand(offset_params)
    if tx_fit is not None:
        tx_offsets, offset_params = tx_fit.expand(offset_params)
    return LogFit(
        model=model,
        rx_offsets=rx_offsets,
        tx_offsets=tx_offsets,
        residual_sigma=sigma,
        n_samples=int(d.size),
        max_range=max_range,
        robust=robust,
        aic=aic,
        bic=bic,
    )


class _OffsetDesign:
    """Design columns for per-index offsets constrained to mean zero over the observed indices.

    The last observed index's offset is minus the sum of the others, so the columns are the
    one-hot indicator of each other observed index minus the indicator of the last one.
    """

    def __init__(self, index: NDArray[np.intp], n_levels: int | None, what: str) -> None:
        observed = np.unique(index)
        self.n_levels = int(observed.max()) + 1 if n_levels is None else int(n_levels)
        if observed.size and observed.max() >= self.n_levels:
            raise ValueError(f"{what}_index has values up to {observed.max()}, but n_{what}={n_levels}")
        self.observed = observed
        one_hot = (index[:, None] == observed[None, :]).astype(np.float64)
        self.columns = one_hot[:, :-1] - one_hot[:, -1:]

    def expand(self, params: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n_free = self.observed.size - 1
        free, rest = params[:n_free], params[n_free:]
        offsets = np.zeros(self.n_levels)
        offsets[self.observed] = np.append(free, -free.sum())
        return offsets, rest


def _index_array(index: ArrayLike | None, size: int, what: str) -> NDArray[np.intp] | None:
    if index is None:
        return None
    index = np.asarray(index).ravel()
    if index.size != size or not np.issubdtype(index.dtype, np.integer) or np.any(index < 0):
        raise ValueError(f"{what} must hold {size} non-negative integers, one per sample")
    return index.astype(np.intp)


def _bisquare(z: NDArray[np.float64]) -> NDArray[np.float64]:
    """Tukey's bisquare as a scipy least_squares loss: ρ(z) for z = (r/c)², with ρ' and ρ''."""
    inside = z < 1.0
    u = np.where(inside, 1.0 - z, 0.0)
    return np.vstack([np.where(inside, (1.0 - u**3) / 3.0, 1.0 / 3.0), u**2, -2.0 * u])


def _inlier_sigma(residual: NDArray[np.float64], n_params: int) -> float:
    """σ of a robust fit: the standard deviation of the residuals within the bisquare's reach
    (|r| < BISQUARE_C MAD-scales, the ones it gave weight), with the fit's degrees of freedom and
    corrected for the Gaussian tails the cut leaves out.

    Not the MAD-based scale itself, which the fit steers by: radios report whole dBm and
    calibration links have a few fixed lengths (RNs on a grid, a formation's own offsets), so the
    residuals sit on a few lattices and their median absolute deviation jumps between a few
    values. On the demo's calibration readings, 800 of them gave σ from 2.44 to 3.4 dB for a
    3.0 dB truth (standard deviation 0.17 dB; this estimate 0.06 dB), and a σ 10 % under the
    truth is enough for the fuser's consistency monitor to restart every track again and again
    (the χ² bound over 3 s of 20 readings per update is 1.2 times its degrees of freedom)."""
    inside = np.abs(residual) < BISQUARE_C * _mad_sigma(residual)
    kept = residual[inside]
    dof = kept.size - n_params
    if dof <= 0:
        return _mad_sigma(residual)
    return float(np.sqrt(kept @ kept / dof / _TRUNCATED_VARIANCE)) or _mad_sigma(residual)


def _mad_sigma(residual: NDArray[np.float64]) -> float:
    mad = float(np.median(np.abs(residual - np.median(residual))))
    return _MAD_TO_SIGMA * mad if mad > 0 else float(np.std(residual)) or 1e-12


def _information_criteria(residual: NDArray[np.float64], k: int) -> tuple[float, float]:
    n = residual.size
    variance = max(float(residual @ residual) / n, 1e-300)
    log_likelihood = -0.5 * n * (np.log(2.0 * np.pi * variance) + 1.0)
    return 2.0 * k - 2.0 * log_likelihood, k * np.log(n) - 2.0 * log_likelihood


def compare_models(
    d: ArrayLike,
    rss: ArrayLike,
    candidates: dict[str, PathLossModel],
    n_params: dict[str, int],
) -> list[ModelScore]:
    """Score candidate models on (distance, RSS) samples; best (lowest BIC) first.

    `n_params[name]` is how many parameters were fitted to make that candidate (count σ too), the
    penalty of AIC/BIC. `bias` is the mean residual (measured − model) and `residual_sigma` the
    residuals' standard deviation about it; the likelihood uses their RMS, so a biased model
    is penalised as it should be.
    """
    d = np.asarray(d, dtype=np.float64).ravel()
    rss = np.asarray(rss, dtype=np.float64).ravel()
    keep = np.isfinite(d) & np.isfinite(rss)
    d, rss = d[keep], rss[keep]
    if d.size < 2:
        raise ValueError("need at least two finite samples to compare models")
    missing = set(candidates) - set(n_params)
    if missing:
        raise ValueError(f"n_params has no entry for {sorted(missing)}")
    scores = []
    for name, model in candidates.items():
        residual = rss - model.mean_rss(d)
        aic, bic = _information_criteria(residual, n_params[name])
        scores.append(
            ModelScore(
                name=name,
                residual_sigma=float(np.std(residual)),
                bias=float(np.mean(residual)),
                aic=aic,
                bic=bic,
            )
        )
    return sorted(scores, key=lambda score: score.bic)


def link_bias(
    rx_offsets: ArrayLike | None,
    tx_offsets: ArrayLike | None,
    rn_index: ArrayLike,
    mn_index: ArrayLike,
) -> NDArray[np.float64]:
    """(M, N) offsets `g_j + t_i` to add to the mean RSS of link (node i, RN j).

    `rn_index[j]` / `mn_index[i]` say which fitted offset belongs to the j-th RN / i-th node of the
    formation; a missing offset set contributes zeros.
    """
    rn_index = np.asarray(rn_index, dtype=np.intp).ravel()
    mn_index = np.asarray(mn_index, dtype=np.intp).ravel()
    bias = np.zeros((mn_index.size, rn_index.size))
    if rx_offsets is not None:
        bias += np.asarray(rx_offsets, dtype=np.float64)[rn_index][None, :]
    if tx_offsets is not None:
        bias += np.asarray(tx_offsets, dtype=np.float64)[mn_index][:, None]
    return bias
