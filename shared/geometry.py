"""Formation geometry: where each node of a rigid formation is, given the host and the attitude.

SPEC §1: world frame ENU, body frame x forward / y left / z up, `R = Rz(yaw)·Ry(pitch)·Rx(roll)`,
angles in radians, `x_i = x_1 + R·b_i`. In 2D only the yaw is used (the carrier is assumed level).
Row 0 of the body offsets is the host itself, normally (0, 0[, 0]).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation


def rotation_matrices(attitude: ArrayLike) -> NDArray[np.float64]:
    """(..., 3) [roll, pitch, yaw] in radians → (..., 3, 3) body-to-world rotations."""
    attitude = np.asarray(attitude, dtype=np.float64)
    if attitude.shape[-1:] != (3,):
        raise ValueError(f"attitude must have shape (..., 3) [roll, pitch, yaw], got {attitude.shape}")
    flat = attitude.reshape(-1, 3)
    # Intrinsic Z-Y'-X'' with angles (yaw, pitch, roll) composes exactly Rz·Ry·Rx.
    matrices = Rotation.from_euler("ZYX", flat[:, ::-1]).as_matrix()
    return matrices.reshape(attitude.shape[:-1] + (3, 3))


def world_offsets(body_offsets: ArrayLike, attitude: ArrayLike) -> NDArray[np.float64]:
    """(M, D) body-frame offsets and (..., 3) attitude → (..., M, D) world-frame offsets R·b_i."""
    body = np.asarray(body_offsets, dtype=np.float64)
    attitude = np.asarray(attitude, dtype=np.float64)
    if body.ndim != 2 or body.shape[1] not in (2, 3):
        raise ValueError(f"body_offsets must have shape (M, 2) or (M, 3), got {body.shape}")
    if attitude.shape[-1:] != (3,):
        raise ValueError(f"attitude must have shape (..., 3) [roll, pitch, yaw], got {attitude.shape}")
    if body.shape[1] == 2:
        yaw = attitude[..., 2]
        c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
        bx, by = body[:, 0], body[:, 1]
        return np.stack([c * bx - s * by, s * bx + c * by], axis=-1)
    return np.einsum("...ab,mb->...ma", rotation_matrices(attitude), body)


def node_positions(host: ArrayLike, offsets_world: ArrayLike) -> NDArray[np.float64]:
    """(..., D) host positions and (..., M, D) world offsets → (..., M, D) node positions."""
    host = np.asarray(host, dtype=np.float64)
    offsets_world = np.asarray(offsets_world, dtype=np.float64)
    return host[..., None, :] + offsets_world
