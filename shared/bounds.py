"""Cramér–Rao bounds for RSS localization: the static CRLB and the tracking PCRB (SPEC §1).

A filter's efficiency is its RMSE over the bound on the same trajectories. The readings are the
absolute RSS of every node of the formation at every RN, independent Gaussian with the model's σ,
so one reading contributes `g gᵀ / σ²` to the Fisher information of the host position, g its
gradient (the position block of the EKF's H row, distance guard included).
"""

from __future__ import annotations

import numpy as np
from cofuse.shared.ekf import RssMeasurementModel, constant_velocity
from cofuse.shared.pathloss import PathLossModel
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def fisher_information(
    node_positions: ArrayLike,
    rn_positions: ArrayLike,
    path_loss: PathLossModel,
    mask: ArrayLike | None = None,
) -> Array:
    """Fisher information (..., D, D) of the host position from one epoch of readings.

    `node_positions` (..., M, D) are where the formation's nodes are (row 0 the host); `mask`
    (..., M, N) says which readings exist (default: all). The nodes move rigidly with the host, so
    every node's readings inform the host position.
    """
    nodes = np.asarray(node_positions, dtype=np.float64)
    model = RssMeasurementModel(rn_positions, path_loss)
    D = model.D
    if nodes.ndim < 2 or nodes.shape[-1] != D:
        raise ValueError(f"node_positions must be (..., M, {D}), got {nodes.shape}")
    host = nodes[..., 0, :]
    state = np.concatenate([host, np.zeros_like(host)], axis=-1)
    _, gradient = model.components(state, nodes - host[..., None, :], path_loss.d_min)
    weight = np.full(gradient[0].shape, 1.0 / model.sigma2)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != nodes.shape[:-1] + (model.N,):
            raise ValueError(f"mask must be {nodes.shape[:-1] + (model.N,)}, got {mask.shape}")
        weight = weight * mask.reshape(weight.shape)
    J = np.empty(nodes.shape[:-2] + (D, D))
    for a in range(D):
        for c in range(a, D):
            J[..., a, c] = J[..., c, a] = np.sum(weight * gradient[a] * gradient[c], axis=-1)
    return J


def static_crlb(
    node_positions: ArrayLike,
    rn_positions: ArrayLike,
    path_loss: PathLossModel,
    mask: ArrayLike | None = None,
) -> Array:
    """CRLB (..., D, D) of the host position from one epoch alone: the inverse Fisher information.

    Raises ValueError where the readings do not determine the position (singular information,
    e.g. fewer than D RNs heard, or all of them on one line).
    """
    J = fisher_information(node_positions, rn_positions, path_loss, mask)
    eigenvalues = np.linalg.eigvalsh(J)
    if np.any(eigenvalues[..., 0] <= 1e-12 * np.maximum(eigenvalues[..., -1], 1e-300)):
        raise ValueError("the readings do not determine the position: singular Fisher information")
    return np.linalg.inv(J)


def posterior_crb(
    host_positions: ArrayLike,
    offsets_world: ArrayLike,
    T_steps: ArrayLike,
    q: float,
    P0: ArrayLike,
    rn_positions: ArrayLike,
    path_loss: PathLossModel,
    mask: ArrayLike | None = None,
) -> Array:
    """Posterior CRB J⁻¹ (T, S, S) after each epoch's readings along a known trajectory.

    The timeline matches the filter's: the prior is N(x0, P0) before the first epoch, and epoch t
    is a prediction over `T_steps[t]` seconds with the constant-velocity model of intensity q (the
    filter's q) followed by the readings at `host_positions[t]` + `offsets_world[t]`, masked by
    `mask[t]` (T, M, N). Tichavský's recursion `J_{k+1} = D22 − D21 (J_k + D11)⁻¹ D12` with
    `D11 = Fᵀ Q⁻¹ F`, `D12 = −Fᵀ Q⁻¹`, `D22 = Q⁻¹ + E[Hᵀ R⁻¹ H]` is evaluated in its equivalent
    covariance form `J⁻¹ ← ((F J⁻¹ Fᵀ + Q)⁻¹ + E[Hᵀ R⁻¹ H])⁻¹`, which needs no Q⁻¹ and so also
    holds for T = 0. E[Hᵀ R⁻¹ H] is the Fisher information at the true positions: for a known
    deterministic trajectory, the standard choice.
    """
    host = np.asarray(host_positions, dtype=np.float64)
    offsets_world = np.asarray(offsets_world, dtype=np.float64)
    T_steps = np.asarray(T_steps, dtype=np.float64)
    P0 = np.asarray(P0, dtype=np.float64)
    steps, D = host.shape
    S = 2 * D
    if offsets_world.shape[0] != steps or offsets_world.shape[2] != D or T_steps.shape != (steps,):
        raise ValueError(f"offsets_world must be ({steps}, M, {D}) and T_steps ({steps},), got "
                         f"{offsets_world.shape} and {T_steps.shape}")
    if P0.shape != (S, S):
        raise ValueError(f"P0 must be ({S}, {S}), got {P0.shape}")
    if not np.all(np.isfinite(T_steps) & (T_steps >= 0)):
        raise ValueError("T_steps must be finite and ≥ 0 s")
    information = fisher_information(host[:, None, :] + offsets_world, rn_positions, path_loss, mask)
    F, Q = constant_velocity(D, T_steps, q)
    bound = np.empty((steps, S, S))
    B = P0
    eye = np.eye(D)
    for t in range(steps):
        B = F[t] @ B @ F[t].T + Q[t]
        # (B⁻¹ + E I_t Eᵀ)⁻¹ = B − B E (I + I_t B_pp)⁻¹ I_t Eᵀ B, E selecting the position.
        G = B[:, :D]
        B = B - G @ np.linalg.solve(eye + information[t] @ B[:D, :D], information[t] @ G.T)
        B = 0.5 * (B + B.T)
        bound[t] = B
    return bound


def pcrb_position_rms(J_inv: ArrayLike) -> float:
    """sqrt(mean over epochs of trace(position block of J⁻¹)): the bound on the position RMSE."""
    J_inv = np.asarray(J_inv, dtype=np.float64)
    D = J_inv.shape[-1] // 2
    return float(np.sqrt(np.mean(np.trace(J_inv[..., :D, :D], axis1=-2, axis2=-1))))
