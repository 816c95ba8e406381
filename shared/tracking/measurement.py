"""The measurement model of a formation: the path-loss model a model message describes, the
per-link offsets, and slant ranges for a 2D site with heights."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from cofuse.shared import pathloss
from cofuse.shared.ekf import (
    RssMeasurementModel,
)
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.pathloss import D_MIN, PathLossModel
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


class SlantRangeMeasurementModel(RssMeasurementModel):
    """RSS readings of a 2D site whose nodes sit at known heights: the link distance is the
    slant range `sqrt(‖x_i − X_j‖² + Δh_ij²)`, Δh_ij (M, N) the node's height minus the RN's.

    A tag on a robot's mast or a lanyard keeps its height, so tracking x, y with the true slant
    range beats both ignoring the heights (every short link then reads as too close) and a 3D
    filter whose height is barely observable when the anchors are at similar heights. The
    Jacobian w.r.t. the horizontal host position is `slope(d)·(x_i − X_j)/d` with the slant d.
    Absolute RSS only (no DRSS).
    """

    LINK_ARRAYS = ("bias", "height_delta")

    def __init__(self, rn_positions: ArrayLike, path_loss: PathLossModel,
                 bias: ArrayLike | None, height_delta: ArrayLike) -> None:
        super().__init__(rn_positions, path_loss, bias)
        self.height_delta = np.array(height_delta, dtype=np.float64)
        if self.height_delta.ndim not in (2, 3) or self.height_delta.shape[-1] != self.N:
            raise ValueError(f"height_delta must be (M, {self.N}) or (K, M, {self.N}), got "
                             f"{self.height_delta.shape}")

    def predict(self, x: Array, offsets_world: Array, d_min: float = D_MIN
                ) -> tuple[Array, Array]:
        D = self.D
        diff = x[..., None, None, :D] + offsets_world[..., :, None, :] - self.rn_positions
        d = np.sqrt(np.sum(diff * diff, axis=-1) + self.height_delta ** 2)
        guarded = np.maximum(d, d_min)
        h = self.path_loss.mean_rss(guarded)
        slope = np.where(d >= d_min, self.path_loss.slope(guarded), 0.0)
        if self.bias is not None:
            h = h + self.bias
        H_position = diff * (slope / guarded)[..., None]
        L = d.shape[-2] * d.shape[-1]
        return h.reshape(h.shape[:-2] + (L,)), H_position.reshape(d.shape[:-2] + (L, D))

def measurement_model(rn_positions: ArrayLike, path_loss: PathLossModel,
                      bias: ArrayLike | None = None, height_delta: ArrayLike | None = None
                      ) -> RssMeasurementModel:
    """The measurement model for a formation: slant ranges when heights are given."""
    if height_delta is None:
        return RssMeasurementModel(rn_positions, path_loss, bias)
    return SlantRangeMeasurementModel(rn_positions, path_loss, bias, height_delta)

def path_loss_from_message(model: PathLossModelMsg) -> PathLossModel:
    """The PathLossModel a PathLossModelMsg (wire or model.json) describes."""
    if model.kind == "ieee":
        return pathloss.IEEE802154(pt_dbm=model.pt_dbm, sigma=model.sigma)
    return pathloss.LogDistance(A=model.A, n=model.n, sigma=model.sigma, d0=model.d0)

def model_for_formation(model: PathLossModelMsg, rn_names: Sequence[str], nodes: Sequence[str]
                        ) -> tuple[PathLossModel, Array]:
    """(path-loss model, bias (M, N)) of one formation: bias_ij = rx_offsets[RN j] +
    tx_offsets[node i]; a node or RN the model has no offset for gets 0 dB."""
    rx = np.array([model.rx_offsets.get(name, 0.0) for name in rn_names], dtype=np.float64)
    tx = np.array([model.tx_offsets.get(name, 0.0) for name in nodes], dtype=np.float64)
    bias = pathloss.link_bias(rx, tx, np.arange(len(rn_names)), np.arange(len(nodes)))
    return path_loss_from_message(model), bias
