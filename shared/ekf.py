"""The cooperative EKF of SPEC §1: one host state per formation, RSS readings of every node.

Symbols follow the paper and robot_localization: state x, covariance P, transition F, process
noise Q, measurement Jacobian H, measurement noise R, innovation ν, its covariance S, gain K,
readings z. Shapes: K formations in a batch, M nodes per formation, N reference nodes (RN),
D = 2 or 3 spatial dimensions, S = 2·D state size, L = M·N stacked readings (k = i·N + j for node
i, RN j, both counted from 0). A missing reading is NaN in z; anything else that is not finite
(±inf) is treated as missing too, so bad input never reaches x or P.

Two engines implement `EkfEngine`:

* `FilterpyEngine` — K `filterpy.kalman.ExtendedKalmanFilter`s, the readable reference. Missing
  and rejected readings are removed from z, H and R before the filterpy update.
* `BatchedEngine` — all K formations in vectorised numpy with no Python loop over K. Missing and
  rejected readings get zero weight in R⁻¹ (zeroed rows of H and ν with R kept positive), which is
  exactly the removal. The gain is computed through the push-through identity
  `K = P Hᵀ S⁻¹ = (I + P Hᵀ R⁻¹ H)⁻¹ P Hᵀ R⁻¹`: H has non-zero columns only for the host position,
  so every matrix to invert is D × D instead of L × L. The covariance update is the same Joseph
  form `P = (I − K H) P (I − K H)ᵀ + K R Kᵀ`; with `C = (I + P Hᵀ R⁻¹ H)⁻¹ P[:, :D]` (S × D),
  `K = C H_posᵀ R⁻¹`, `K H = [C Y, 0]` and `K R Kᵀ = C Y Cᵀ` where `Y = Hᵀ R⁻¹ H` (D × D), so no
  L-sized matrix is ever formed.
  The tests hold the two engines to 1e-9 of each other.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, Protocol

import numpy as np
from cofuse.shared.pathloss import D_MIN, PathLossModel
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

Array = NDArray[np.float64]


class State2D(IntEnum):
    """Indices of the 2D state [x, y, vx, vy] of the host node."""

    X = 0
    Y = 1
    VX = 2
    VY = 3


class State3D(IntEnum):
    """Indices of the 3D state [x, y, z, vx, vy, vz] of the host node."""

    X = 0
    Y = 1
    Z = 2
    VX = 3
    VY = 4
    VZ = 5


def position_slice(D: int) -> slice:
    """The host position inside the state of a D-dimensional filter."""
    return slice(0, D)


def velocity_slice(D: int) -> slice:
    """The host velocity inside the state of a D-dimensional filter."""
    return slice(D, 2 * D)


def constant_velocity(D: int, T: ArrayLike, q: float) -> tuple[Array, Array]:
    """Constant-velocity F and Q for a time step T (scalar → (S, S); shape (K,) → (K, S, S)).

    `F = [[I, T·I], [0, I]]`, `Q = q·[[T³/3·I, T²/2·I], [T²/2·I, T·I]]`, q the white-noise
    acceleration intensity in m²/s³.
    """
    _check_dimension(D)
    T = np.asarray(T, dtype=np.float64)
    eye = np.eye(D)
    F = np.broadcast_to(np.eye(2 * D), T.shape + (2 * D, 2 * D)).copy()
    F[..., :D, D:] = T[..., None, None] * eye
    Q = np.empty_like(F)
    T_ = T[..., None, None]
    Q[..., :D, :D] = q * T_**3 / 3.0 * eye
    Q[..., :D, D:] = Q[..., D:, :D] = q * T_**2 / 2.0 * eye
    Q[..., D:, D:] = q * T_ * eye
    return F, Q


@dataclass(frozen=True)
class RobustUpdate:
    """How the update treats readings that do not fit (an NLOS link reads 5–15 dB low).

    * "none": the plain EKF update.
    * "huber": IRLS — each reading's R_ii is divided by its Huber weight
      w = min(1, huber_k / |ν_i/√S_ii|), S_ii computed with the current weights; `iterations`
      re-weighting passes, each from the prior, then the update with the final weights.
    * "gate": readings with ν_i²/S_ii above the χ²(1) quantile `gate_probability` are dropped
      (and counted as rejected).
    """

    kind: Literal["none", "huber", "gate"] = "none"
    huber_k: float = 1.5
    gate_probability: float = 0.99
    iterations: int = 3

    def __post_init__(self) -> None:
        if self.kind not in ("none", "huber", "gate"):
            raise ValueError(f"robust kind must be 'none', 'huber' or 'gate', got {self.kind!r}")
        if not (np.isfinite(self.huber_k) and self.huber_k > 0):
            raise ValueError(f"huber_k must be > 0, got {self.huber_k}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be ≥ 1, got {self.iterations}")

    @property
    def gate_threshold(self) -> float:
        """NIS above which a single reading is rejected by the gate."""
        return float(chi2.ppf(self.gate_probability, 1))


@dataclass(frozen=True)
class FilterSettings:
    """What every engine needs besides the measurement model.

    q = 0.05 m²/s³ lets the velocity of a walker (≈ 0.5 m/s) wander by √(q·t) ≈ 0.22 m/s per
    second: enough for turns and stops without letting RSS noise shake the track. `d_min` is the
    distance guard of h and H (the larger of it and the path-loss model's own guard applies).
    """

    D: int
    q: float = 0.05
    robust: RobustUpdate = RobustUpdate()
    d_min: float = D_MIN

    def __post_init__(self) -> None:
        _check_dimension(self.D)
        if not (np.isfinite(self.q) and self.q > 0):
            raise ValueError(f"q must be > 0 m²/s³, got {self.q}")
        if not (np.isfinite(self.d_min) and self.d_min > 0):
            raise ValueError(f"d_min must be > 0 m, got {self.d_min}")

    @property
    def S(self) -> int:
        return 2 * self.D


def _check_dimension(D: int) -> None:
    if D not in (2, 3):
        raise ValueError(f"D must be 2 or 3, got {D}")


class RssMeasurementModel:
    """h(x) and H(x) of the stacked readings of one formation, and their noise R.

    Absolute mode (default): `h_ij = mean_rss(‖x_1 + R b_i − X_j‖) + bias_ij`, R = σ² I.

    DRSS mode (`drss_reference = r`, SPEC §1 / paper Eq. 5–6): the known-position transmitter x_0
    is reference node r itself (x_0 = X_r); `reference_rss[j]` is the RSS of RN r's beacon as
    recorded by RN j (the RN-to-RN readings of ClusterId 0xFC02, averaged as you like). Each
    reading is differenced against its own RN's reference, `z'_ij = z_ij − reference_rss[j]`, which
    cancels A and RN j's receive gain; `h'_ij = mean_rss(d_ij) − mean_rss(‖X_r − X_j‖) + bias_ij`,
    where bias is now the differential transmit offset t_i − t_r (default zero). The readings at
    RN r itself, and at RNs whose reference is NaN, have no reference and count as missing. The
    reference's error (variance `reference_variance`, default σ²: a single reading) is shared by
    every node's reading at the same RN, so `R = σ² I + reference_variance · [same RN]`.

    The Jacobian rows are w.r.t. the host state: `∂h_ij/∂x_1 = slope(d_ij)·(x_i − X_j)/d_ij`
    (R b_i does not depend on x_1), zero for the velocity; slope is 0 inside the guard.
    """

    def __init__(
        self,
        rn_positions: ArrayLike,
        path_loss: PathLossModel,
        bias: ArrayLike | None = None,
        drss_reference: int | None = None,
        *,
        reference_rss: ArrayLike | None = None,
        reference_variance: float | None = None,
    ) -> None:
        self.rn_positions = np.array(rn_positions, dtype=np.float64)
        if self.rn_positions.ndim != 2 or self.rn_positions.shape[1] not in (2, 3):
            raise ValueError(f"rn_positions must have shape (N, 2) or (N, 3), got {self.rn_positions.shape}")
        if not np.all(np.isfinite(self.rn_positions)):
            raise ValueError("rn_positions must be finite")
        N = self.rn_positions.shape[0]
        self._rn_columns = [self.rn_positions[:, a].copy() for a in range(self.D)]
        """X_j by coordinate, each contiguous: `components` subtracts them on every update."""
        self.path_loss = path_loss
        self.bias = None if bias is None else np.array(bias, dtype=np.float64)
        # (K, M, N): one bias per formation of a stack (the model's per-node offsets differ).
        if self.bias is not None and (self.bias.ndim not in (2, 3) or self.bias.shape[-1] != N
                                      or not np.all(np.isfinite(self.bias))):
            raise ValueError(f"bias must be a finite (M, {N}) or (K, M, {N}) array, got shape "
                             f"{self.bias.shape}")
        self.sigma2 = float(path_loss.sigma) ** 2
        self.drss_reference = drss_reference
        self.common_variance = 0.0
        self._reference_rss = np.zeros(N)
        self._reference_mean = np.zeros(N)
        if drss_reference is None:
            if reference_rss is not None or reference_variance is not None:
                raise ValueError("reference_rss and reference_variance only apply with drss_reference")
        else:
            if not 0 <= drss_reference < N:
                raise ValueError(f"drss_reference must index one of the {N} RNs, got {drss_reference}")
            if reference_rss is None:
                raise ValueError("DRSS needs reference_rss: the RSS of the reference RN's beacon at each RN")
            reference = np.array(reference_rss, dtype=np.float64).ravel()
            if reference.shape != (N,):
                raise ValueError(f"reference_rss must have {N} entries, got {reference.size}")
            reference[~np.isfinite(reference)] = np.nan
            reference[drss_reference] = np.nan
            self._reference_rss = reference
            baseline = np.linalg.norm(self.rn_positions - self.rn_positions[drss_reference], axis=1)
            self._reference_mean = path_loss.mean_rss(baseline)
            variance = self.sigma2 if reference_variance is None else float(reference_variance)
            if not (np.isfinite(variance) and variance >= 0):
                raise ValueError(f"reference_variance must be ≥ 0 dB², got {reference_variance}")
            self.common_variance = variance

    LINK_ARRAYS: tuple[str, ...] = ("bias",)
    """The arrays of the model, (M, N) per formation, that `stacked` stacks (None: unused)."""

    def stacked(self, models: Sequence[RssMeasurementModel]) -> RssMeasurementModel:
        """One model for the formations of `models`, which are this model but for their link
        arrays (LINK_ARRAYS): those stacked (K, M, N). Each was checked when its model was
        built, so the stack is not checked again (the live fuser builds one per pass)."""
        stack = copy.copy(self)
        for name in self.LINK_ARRAYS:
            if getattr(self, name) is not None:
                setattr(stack, name, np.array([getattr(m, name) for m in models]))
        return stack

    @property
    def N(self) -> int:
        return self.rn_positions.shape[0]

    @property
    def D(self) -> int:
        return self.rn_positions.shape[1]

    def measurements(self, z: ArrayLike) -> Array:
        """(..., M·N) raw RSS readings → the values the filter compares with h, NaN = missing."""
        z = np.array(z, dtype=np.float64)
        z[~np.isfinite(z)] = np.nan
        if self.drss_reference is not None:
            shape = z.shape
            z = (z.reshape(shape[:-1] + (-1, self.N)) - self._reference_rss).reshape(shape)
        return z

    def predict(self, x: Array, offsets_world: Array, d_min: float = D_MIN) -> tuple[Array, Array]:
        """h (..., L) and the position block of H (..., L, D) at host states x (..., S).

        The velocity columns of H are zero; `jacobian` gives the full (..., L, S) matrix.
        """
        h, gradient = self.components(x, offsets_world, d_min)
        return h, np.stack(gradient, axis=-1)

    def components(self, x: Array, offsets_world: Array, d_min: float = D_MIN) -> tuple[Array, list[Array]]:
        """h (..., L) and ∂h/∂x_a (..., L) for each position coordinate a, at host states x (..., S).

        Coordinate by coordinate so that every array is (..., M, N) and contiguous: this is the
        batched engine's inner loop, several times faster than a (..., M, N, D) layout.
        """
        nodes = x[..., None, :self.D] + offsets_world  # (..., M, D)
        diff = [nodes[..., a, None] - rn for a, rn in enumerate(self._rn_columns)]
        d2 = diff[0] * diff[0]
        for component in diff[1:]:
            d2 += component * component
        d = np.sqrt(d2)  # (..., M, N)
        guarded = np.maximum(d, d_min)
        h = self.path_loss.mean_rss(guarded)
        if self.drss_reference is not None:
            h -= self._reference_mean
        if self.bias is not None:
            h += self.bias
        slope = self.path_loss.slope(guarded)
        coefficient = np.where(d >= d_min, slope / guarded, 0.0)
        L = d.shape[-2] * d.shape[-1]
        flat = d.shape[:-2] + (L,)
        return h.reshape(flat), [(coefficient * component).reshape(flat) for component in diff]

    def h(self, x: ArrayLike, offsets_world: ArrayLike, d_min: float = D_MIN) -> Array:
        """Predicted readings (..., L) for host states x (..., S)."""
        return self.predict(np.asarray(x, np.float64), np.asarray(offsets_world, np.float64), d_min)[0]

    def jacobian(self, x: ArrayLike, offsets_world: ArrayLike, d_min: float = D_MIN) -> Array:
        """Full measurement Jacobian H (..., L, S) w.r.t. the host state."""
        H_position = self.predict(np.asarray(x, np.float64), np.asarray(offsets_world, np.float64), d_min)[1]
        H = np.zeros(H_position.shape[:-1] + (2 * self.D,))
        H[..., : self.D] = H_position
        return H

    def noise_covariance(self, M: int) -> Array:
        """R (L, L) of the M·N stacked readings of one formation."""
        same_rn = np.tile(np.eye(self.N), (M, M))
        return self.sigma2 * np.eye(M * self.N) + self.common_variance * same_rn


@dataclass
class UpdateReport:
    """Per formation: readings used, readings rejected by the robust gate, and the NIS.

    `nis` is νᵀ S⁻¹ ν over the used readings (with the re-weighted R for "huber"), χ² with `used`
    degrees of freedom for a consistent filter; NaN where no reading was used.
    """

    used: NDArray[np.int64]
    rejected: NDArray[np.int64]
    nis: Array


class EkfEngine(Protocol):
    """K formations' host states x (K, S) and covariances P (K, S, S), advanced together."""

    x: Array
    P: Array

    def predict(self, T: ArrayLike) -> None:
        """Advance each formation by its own time step T (K,) ≥ 0 s; T = 0 changes nothing."""

    def update(self, z: ArrayLike, offsets_world: ArrayLike) -> UpdateReport:
        """Fuse readings z (K, M·N) (NaN = missing) taken with node offsets (K, M, D)."""


def _check_inputs(settings: FilterSettings, x0: ArrayLike, P0: ArrayLike) -> tuple[Array, Array]:
    x0 = np.array(x0, dtype=np.float64)
    P0 = np.array(P0, dtype=np.float64)
    S = settings.S
    if x0.ndim != 2 or x0.shape[1] != S or P0.shape != (x0.shape[0], S, S):
        raise ValueError(f"x0 must be (K, {S}) and P0 (K, {S}, {S}), got {x0.shape} and {P0.shape}")
    if not (np.isfinite(x0).all() and np.isfinite(P0).all()):
        raise ValueError("x0 and P0 must be finite")
    return x0, P0


def _time_steps(T: ArrayLike, K: int) -> Array:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (K,):
        T = np.broadcast_to(T, (K,))
    if not (np.isfinite(T) & (T >= 0)).all():
        raise ValueError(f"time steps must be finite and ≥ 0 s, got {T[~(np.isfinite(T) & (T >= 0))][:3]}")
    return T


def _readings(measurement: RssMeasurementModel, z: ArrayLike, offsets_world: ArrayLike,
              K: int, D: int) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Validated (z', offsets, valid): a node whose offset is not finite has all readings missing.
    z' counts only where `valid` (the engines read it nowhere else)."""
    offsets_world = np.asarray(offsets_world, dtype=np.float64)
    if offsets_world.ndim != 3 or offsets_world.shape[0] != K or offsets_world.shape[2] != D:
        raise ValueError(f"offsets_world must be (K={K}, M, D={D}), got {offsets_world.shape}")
    M = offsets_world.shape[1]
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (K, M * measurement.N):
        raise ValueError(f"z must be (K={K}, M·N={M * measurement.N}), got {z.shape}")
    if measurement.bias is not None and measurement.bias.shape[-2] != M:
        raise ValueError(f"the measurement bias is for {measurement.bias.shape[-2]} nodes, offsets for {M}")
    if measurement.drss_reference is not None:
        z = measurement.measurements(z)
    # Absolute readings need no transformation: a non-finite one is masked by `valid`, so it is
    # not replaced by NaN first (a copy and two calls per update).
    valid = np.isfinite(z)
    node_ok = np.isfinite(offsets_world).all(axis=-1)
    if not node_ok.all():
        valid &= np.repeat(node_ok, measurement.N, axis=1)
        offsets_world = np.where(node_ok[..., None], offsets_world, 0.0)
    return z, offsets_world, valid


class FilterpyEngine:
    """The reference engine: one `filterpy.kalman.ExtendedKalmanFilter` per formation.

    Readable rather than fast; `BatchedEngine` must agree with it to 1e-9.
    """

    def __init__(self, settings: FilterSettings, measurement: RssMeasurementModel,
                 x0: ArrayLike, P0: ArrayLike) -> None:
        if measurement.D != settings.D:
            raise ValueError(f"the measurement model is {measurement.D}D, the settings {settings.D}D")
        x0, P0 = _check_inputs(settings, x0, P0)
        self.settings = settings
        self.measurement = measurement
        self.filters = []
        for x, P in zip(x0, P0):
            kf = ExtendedKalmanFilter(dim_x=settings.S, dim_z=1)
            kf.x = x[:, None].copy()
            kf.P = P.copy()
            self.filters.append(kf)

    @property
    def x(self) -> Array:
        return np.stack([kf.x[:, 0] for kf in self.filters])

    @x.setter
    def x(self, value: ArrayLike) -> None:
        for kf, x in zip(self.filters, np.asarray(value, dtype=np.float64)):
            kf.x = x[:, None].copy()

    @property
    def P(self) -> Array:
        return np.stack([kf.P for kf in self.filters])

    @P.setter
    def P(self, value: ArrayLike) -> None:
        for kf, P in zip(self.filters, np.asarray(value, dtype=np.float64)):
            kf.P = P.copy()

    def predict(self, T: ArrayLike) -> None:
        D, q = self.settings.D, self.settings.q
        for kf, dt in zip(self.filters, _time_steps(T, len(self.filters))):
            kf.F = constant_velocity(D, dt, q)[0]
            kf.Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q, block_size=D, order_by_dim=False)
            kf.predict()

    def update(self, z: ArrayLike, offsets_world: ArrayLike) -> UpdateReport:
        K = len(self.filters)
        z, offsets_world, valid = _readings(self.measurement, z, offsets_world, K, self.settings.D)
        R_full = self.measurement.noise_covariance(offsets_world.shape[1])
        used = np.zeros(K, dtype=np.int64)
        rejected = np.zeros(K, dtype=np.int64)
        nis = np.full(K, np.nan)
        robust = self.settings.robust
        for k, kf in enumerate(self.filters):
            rows = np.flatnonzero(valid[k])
            R = R_full[np.ix_(rows, rows)]
            if robust.kind != "none" and rows.size:
                H = self._jacobian(kf.x, offsets_world[k], rows)
                nu = z[k, rows] - self._hx(kf.x, offsets_world[k], rows)[:, 0]
                predicted = np.einsum("ls,st,lt->l", H, kf.P, H)  # (H P Hᵀ)_ii
                if robust.kind == "gate":
                    keep = nu**2 <= robust.gate_threshold * (predicted + np.diag(R))
                    rejected[k] = rows.size - int(keep.sum())
                    rows, R = rows[keep], R[np.ix_(keep, keep)]
                else:
                    w = np.ones(rows.size)
                    for _ in range(robust.iterations):
                        w = _huber_weights(nu, predicted + np.diag(R) / w, robust.huber_k)
                    R = R / np.sqrt(np.outer(w, w))
            if rows.size == 0:
                continue
            kf.update(z[k, rows][:, None], self._jacobian, self._hx, R=R,
                      args=(offsets_world[k], rows), hx_args=(offsets_world[k], rows))
            used[k] = rows.size
            nis[k] = (kf.y.T @ kf.SI @ kf.y).item()
        return UpdateReport(used=used, rejected=rejected, nis=nis)

    def _jacobian(self, x: Array, offsets: Array, rows: NDArray[np.intp]) -> Array:
        return self.measurement.jacobian(x[:, 0], offsets, self.settings.d_min)[rows]

    def _hx(self, x: Array, offsets: Array, rows: NDArray[np.intp]) -> Array:
        return self.measurement.h(x[:, 0], offsets, self.settings.d_min)[rows][:, None]


def _huber_weights(nu: Array, S_diagonal: Array, k: float) -> Array:
    """w = min(1, k / |ν/√S_ii|), written so that ν = 0 gives 1 without dividing by zero."""
    magnitude = np.abs(nu)
    limit = k * np.sqrt(S_diagonal)
    return np.where(magnitude > limit, limit / np.maximum(magnitude, limit), 1.0)


class BatchedEngine:
    """All K formations in vectorised numpy; see the module docstring for the algebra.

    `x` (K, S) and `P` (K, S, S) are plain arrays updated in place: a caller may read them without
    copying each step, and may reset one formation by assigning to its row.
    """

    def __init__(self, settings: FilterSettings, measurement: RssMeasurementModel,
                 x0: ArrayLike, P0: ArrayLike) -> None:
        if measurement.D != settings.D:
            raise ValueError(f"the measurement model is {measurement.D}D, the settings {settings.D}D")
        self.settings = settings
        self.measurement = measurement
        self.x, self.P = _check_inputs(settings, x0, P0)
        self._eye_S = _identity(settings.S)
        self._eye_D = _identity(settings.D)

    def predict(self, T: ArrayLike) -> None:
        D, q = self.settings.D, self.settings.q
        T = _time_steps(T, self.x.shape[0])
        x, P = self.x, self.P
        x_p, x_v = x[:, :D], x[:, D:]
        x_p += T[:, None] * x_v
        # F P Fᵀ + Q block by block, F = [[I, T I], [0, I]], on views of P's blocks (each
        # in-place operation on P[...] would index P twice more).
        P_pp, P_pv, P_vp, P_vv = P[:, :D, :D], P[:, :D, D:], P[:, D:, :D], P[:, D:, D:]
        Tm = T[:, None, None]
        T_vv = Tm * P_vv
        FP_pv = P_pv + T_vv
        FP_vp = P_vp + T_vv
        P_pp += Tm * (P_pv + P_vp) + Tm * Tm * P_vv
        eye = self._eye_D
        P_pp += (q / 3.0) * Tm**3 * eye
        Q_pv = (q / 2.0) * Tm**2 * eye
        np.add(FP_pv, Q_pv, out=P_pv)
        np.add(FP_vp, Q_pv, out=P_vp)
        P_vv += q * Tm * eye

    def update(self, z: ArrayLike, offsets_world: ArrayLike) -> UpdateReport:
        settings, measurement = self.settings, self.measurement
        D = settings.D
        x, P = self.x, self.P
        K = x.shape[0]
        z, offsets_world, valid = _readings(measurement, z, offsets_world, K, D)
        h, G = measurement.components(x, offsets_world, settings.d_min)  # G[a] = ∂h/∂x_a (K, L)
        nu = np.where(valid, z - h, 0.0)
        weight = valid.astype(np.float64)  # R⁻¹ = weight / σ² on the diagonal; 0 removes a reading
        rejected = np.zeros(K, dtype=np.int64)
        robust = settings.robust
        if robust.kind != "none":
            R_ii = measurement.sigma2 + measurement.common_variance
            predicted = _quadratic_form(G, P)  # (H P Hᵀ)_ii
            if robust.kind == "gate":
                gated = valid & (nu * nu > robust.gate_threshold * (predicted + R_ii))
                rejected = np.count_nonzero(gated, axis=1)
                weight[gated] = 0.0
                nu[gated] = 0.0
            else:
                w = np.ones_like(weight)
                for _ in range(robust.iterations):
                    w = _huber_weights(nu, predicted + R_ii / w, robust.huber_k)
                weight *= w

        Y, b, e = self._information(G, nu, weight, offsets_world.shape[1])
        # C = (I + P Hᵀ R⁻¹ H)⁻¹ P[:, :, :D]; K = C H_posᵀ R⁻¹, K H = [C Y, 0], K ν = C b.
        P_pp, P_vp = P[:, :D, :D], P[:, D:, :D]
        B = P_pp @ Y
        B.reshape(K, D * D)[:, ::D + 1] += 1.0  # + I: B is a fresh contiguous stack
        C_p = _solve_small(B, P_pp)
        C = np.concatenate([C_p, P_vp - P_vp @ (Y @ C_p)], axis=1)  # (K, S, D)
        CY = C @ Y
        K_nu = np.einsum("ksd,kd->ks", C, b)
        I_KH = self._eye_S[None].repeat(K, axis=0)
        I_KH_p = I_KH[:, :, :D]  # a view: I − K H differs from I in its position columns
        I_KH_p -= CY
        P[...] = I_KH @ P @ I_KH.transpose(0, 2, 1) + CY @ C.transpose(0, 2, 1)
        x += K_nu
        used = (weight != 0).sum(axis=1)
        nis = e - (b * K_nu[:, :D]).sum(axis=1)
        return UpdateReport(used=used, rejected=rejected, nis=np.where(used > 0, nis, np.nan))

    def _information(self, G: list[Array], nu: Array, weight: Array, M: int) -> tuple[Array, Array, Array]:
        """Y = Hᵀ R⁻¹ H (K, D, D), b = Hᵀ R⁻¹ ν (K, D), e = νᵀ R⁻¹ ν (K,) over the used readings.

        R⁻¹ is that of the used readings only, re-weighted. With an error of variance c shared by
        the readings at one RN (DRSS), Sherman–Morrison on each RN's block gives
        R⁻¹ = diag(ω²)/σ² − γ ω ωᵀ, ω = √weight, γ = c / (σ² (σ² + m c)), m the RN's used readings.
        """
        sigma2 = self.measurement.sigma2
        r_inv = weight / sigma2
        D = len(G)
        K = nu.shape[0]
        RG = [r_inv * g for g in G]
        # The terms of Y's upper triangle, b and e, summed over the readings in one reduction
        # (each row as its own sum would: the same additions in the same order).
        pairs = _upper_triangle(D)
        terms = np.empty((len(pairs) + D + 1,) + nu.shape)
        for j, (a, c) in enumerate(pairs):
            np.multiply(RG[a], G[c], out=terms[j])
        for a in range(D):
            np.multiply(RG[a], nu, out=terms[len(pairs) + a])
        np.multiply(r_inv * nu, nu, out=terms[-1])
        sums = terms.sum(axis=2)
        Y = sums[_symmetric_index(D)].T.reshape(K, D, D)
        b = sums[len(pairs):len(pairs) + D].T.copy()
        e = sums[-1]
        common = self.measurement.common_variance
        if common > 0:
            K, N = nu.shape[0], self.measurement.N
            omega = np.sqrt(weight).reshape(K, M, N)
            gamma = common / (sigma2 * (sigma2 + np.count_nonzero(omega, axis=1) * common))  # (K, N)
            g = np.stack([np.sum(omega * ga.reshape(K, M, N), axis=1) for ga in G], axis=-1)  # (K, N, D)
            s = np.sum(omega * nu.reshape(K, M, N), axis=1)  # (K, N)
            gg = g * gamma[..., None]
            Y = Y - np.swapaxes(gg, 1, 2) @ g
            b = b - np.sum(gg * s[..., None], axis=1)
            e = e - np.sum(gamma * s * s, axis=1)
        return Y, b, e


@functools.cache
def _identity(n: int) -> Array:
    """np.eye(n), made once (the live fuser makes an engine per pass); read-only, as shared."""
    eye = np.eye(n)
    eye.setflags(write=False)
    return eye


@functools.cache
def _upper_triangle(D: int) -> list[tuple[int, int]]:
    """The (a, c) with a ≤ c of a symmetric D × D matrix, row by row."""
    return [(a, c) for a in range(D) for c in range(a, D)]


@functools.cache
def _symmetric_index(D: int) -> Array:
    """For each entry of a D × D symmetric matrix, row-major, its place in `_upper_triangle`."""
    pairs = _upper_triangle(D)
    return np.array([pairs.index((min(a, c), max(a, c))) for a in range(D) for c in range(D)])


def _quadratic_form(G: list[Array], P: Array) -> Array:
    """(H P Hᵀ)_ii (K, L) from the position columns G[a] (K, L) of H."""
    D = len(G)
    total = np.zeros_like(G[0])
    for a in range(D):
        total += P[:, a, a, None] * G[a] * G[a]
        for c in range(a + 1, D):
            total += (P[:, a, c, None] + P[:, c, a, None]) * G[a] * G[c]
    return total


_ADJUGATE_2X2 = np.array([3, 1, 2, 0])
_ADJUGATE_SIGNS = np.array([1.0, -1.0, -1.0, 1.0])


def _solve_small(B: Array, rhs: Array) -> Array:
    """B⁻¹ rhs for stacks of 2×2 or 3×3 B by the adjugate: no per-matrix LAPACK call.

    B = I + P_pp Y has eigenvalues ≥ 1 (P_pp Y is similar to a PSD matrix), so det(B) ≥ 1.
    """
    if B.shape[-1] == 2:
        flat = B.reshape(-1, 4)  # B: a fresh contiguous stack
        # [[d, -b], [-c, a]]: a gather and exact sign flips, contiguous as the product expects.
        adjugate = (flat[:, _ADJUGATE_2X2] * _ADJUGATE_SIGNS).reshape(B.shape)
        det = flat[:, 0] * flat[:, 3] - flat[:, 1] * flat[:, 2]
    else:
        cols = [B[:, :, 0], B[:, :, 1], B[:, :, 2]]
        # Rows of the adjugate are cross products of B's columns.
        adjugate = np.stack([np.cross(cols[1], cols[2]), np.cross(cols[2], cols[0]), np.cross(cols[0], cols[1])], 1)
        det = np.sum(cols[0] * adjugate[:, 0, :], axis=-1)
    return (adjugate @ rhs) / det[:, None, None]


def initial_state(
    z: ArrayLike,
    offsets_world: ArrayLike,
    measurement: RssMeasurementModel,
    *,
    position_std: float = 3.0,
    velocity_std: float = 1.0,
) -> tuple[Array, Array]:
    """Start tracks from readings alone: (x0 (K, S), P0 (K, S, S)).

    The host position is the centroid of the candidates X_j − R b_i of every reading (node i
    heard at RN j), weighted by 1/d̂², d̂ the distance at which the path-loss model predicts that
    RSS. Velocity starts at zero. P0 = diag(position_std² I, velocity_std² I): 3 m covers the
    centroid's error when RNs are a few metres apart, 1 m/s a walker's speed. Raw RSS is used in
    both absolute and DRSS mode. A formation without any finite reading cannot start: ValueError.
    """
    offsets_world = np.asarray(offsets_world, dtype=np.float64)
    K, M, D = offsets_world.shape
    N = measurement.N
    z = np.asarray(z, dtype=np.float64).reshape(K, M, N)
    if D != measurement.D:
        raise ValueError(f"offsets are {D}D, the measurement model {measurement.D}D")
    heard = np.isfinite(z) & np.all(np.isfinite(offsets_world), axis=-1)[..., None]
    silent = np.flatnonzero(~heard.any(axis=(1, 2)))
    if silent.size:
        raise ValueError(f"formations {silent.tolist()} have no finite reading to start a track from")
    distance = _invert_path_loss(measurement.path_loss, np.where(heard, z, -np.inf))
    weight = np.where(heard, 1.0 / distance**2, 0.0)
    candidates = measurement.rn_positions[None, None] - np.where(heard[..., None], offsets_world[:, :, None, :], 0.0)
    host = np.sum(weight[..., None] * candidates, axis=(1, 2)) / np.sum(weight, axis=(1, 2))[:, None]
    x0 = np.concatenate([host, np.zeros((K, D))], axis=1)
    P0 = np.broadcast_to(np.diag([position_std**2] * D + [velocity_std**2] * D), (K, 2 * D, 2 * D)).copy()
    return x0, P0


def _invert_path_loss(path_loss: PathLossModel, rss: Array) -> Array:
    """Distance at which the model's mean RSS equals rss (monotone, tabulated d_min … 1 km)."""
    table_d = np.geomspace(path_loss.d_min, 1000.0, 512)
    table_rss = path_loss.mean_rss(table_d)  # decreasing in d; np.interp wants increasing x
    return np.interp(rss, table_rss[::-1], table_d[::-1])
