"""Formation geometry: where each node of a rigid formation is, given the host and the attitude.

SPEC §1: world frame ENU, body frame x forward / y left / z up, `R = Rz(yaw)·Ry(pitch)·Rx(roll)`,
angles in radians, `x_i = x_1 + R·b_i`. In 2D only the yaw is used (the carrier is assumed level).
Row 0 of the body offsets is the host itself, normally (0, 0[, 0]).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

Array = NDArray[np.float64]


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


def world_offsets_many(body_offsets: Array, attitude: Array) -> NDArray[np.float64]:
    """(K, M, D) body-frame offsets of K formations and their (K, 3) attitudes → (K, M, D)
    world-frame offsets, each `world_offsets(body_offsets[k], attitude[k])` with the same
    floating-point operations (the fuser's stacked update and `cofuse track`'s one formation at
    a time agree bit for bit)."""
    if body_offsets.shape[-1] == 2:
        yaw = attitude[:, 2]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        bx, by = body_offsets[..., 0], body_offsets[..., 1]
        out = np.empty(body_offsets.shape)
        out[..., 0] = c * bx - s * by
        out[..., 1] = s * bx + c * by
        return out
    return np.stack([world_offsets(b, a) for b, a in zip(body_offsets, attitude)])


def node_positions(host: ArrayLike, offsets_world: ArrayLike) -> NDArray[np.float64]:
    """(..., D) host positions and (..., M, D) world offsets → (..., M, D) node positions."""
    host = np.asarray(host, dtype=np.float64)
    offsets_world = np.asarray(offsets_world, dtype=np.float64)
    return host[..., None, :] + offsets_world


class FloorOutline:
    """The polygon of the floor where carriers can be (x, y), and the projection onto it.

    RSS readings that are all weaker than the model expects (a body or a wall in the way) pull
    an estimate away from every anchor, out of the building, where nothing stops it. Knowing the
    floor, the tracker moves such an estimate to the nearest point of the outline ("estimate
    projection", D. Simon, IET Control Theory Appl. 4(8), 2010, with the identity weighting) and
    removes the outward part of its velocity. The covariance is left as it is: the projection
    corrects the mean, and the next readings are still weighted with the filter's uncertainty.
    """

    @classmethod
    def of(cls, vertices: ArrayLike | None) -> FloorOutline | None:
        """The outline of a site's `outline_vertices`, None when it has none."""
        return None if vertices is None else cls(vertices)

    def __init__(self, vertices: ArrayLike) -> None:
        v = np.array(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"an outline needs (V >= 3, 2) finite vertices, got {v.shape}")
        if np.array_equal(v[0], v[-1]):
            v = v[:-1]
        self.vertices = v
        self._a = v
        self._b = np.roll(v, -1, axis=0)
        self._ab = self._b - self._a
        self._ab2 = np.maximum(np.sum(self._ab ** 2, axis=1), 1e-300)

    def contains(self, p: Array) -> bool:
        """Even-odd rule; a point on the boundary may count either way."""
        a, b = self._a, self._b
        crosses = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x = a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        return bool(np.count_nonzero(crosses & (p[0] < x)) % 2)

    def project(self, p: Array) -> tuple[Array, Array | None]:
        """(p, None) when p is inside; else (nearest point of the outline, unit outward normal
        p − nearest, normalised)."""
        p = np.asarray(p, dtype=np.float64)
        if self.contains(p):
            return p, None
        t = np.clip(np.sum((p - self._a) * self._ab, axis=1) / self._ab2, 0.0, 1.0)
        nearest = self._a + t[:, None] * self._ab
        k = int(np.argmin(np.sum((nearest - p) ** 2, axis=1)))
        outward = p - nearest[k]
        return nearest[k], outward / max(float(np.linalg.norm(outward)), 1e-300)

    def bounds(self) -> tuple[Array, Array]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)
