"""Per-epoch position fixes that users compare a tracker against, computed on the same readings.

- `multilaterate`: non-linear least squares on the RSS-to-distance model — the fix that
  minimises the standardised RSS residuals of one epoch (scipy.optimize.least_squares), started
  at the weighted centroid and kept inside a box: the floor outline's bounding box when the site
  has an outline, else the anchors' bounding box grown by a margin. Without it, a single epoch
  whose readings all sit 6 dB below the model "explains" them with a fix tens of metres outside
  the building, which no user would accept.
- `weighted_centroid`: the classic weighted centroid (Blumenthal et al., 2007) over the D + 1
  strongest readings (the fewest that span the space), weighted by received power in mW. Fewer
  but stronger readings are nearer and more reliable; weighting by 1/d from the model did worse on
  the real data (docs/real-data.md).

Both know the formation: node i's reading of RN j is a reading of the host at X_j − R·b_i, and
the model's per-link offsets are removed from the RSS before use. Given the floor outline, both
move a fix that falls outside it to the nearest point of the outline, exactly as the tracker
does: the comparison then measures the estimators, not who knew the floor plan. Neither keeps
any state.
"""

from __future__ import annotations

import numpy as np
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.pathloss import PathLossModel
from numpy.typing import NDArray
from scipy.optimize import least_squares

DEFAULT_MARGIN_M = 2.0


def link_distances(host: NDArray[np.float64], offsets_world: NDArray[np.float64],
                   rn_positions: NDArray[np.float64], height_delta: NDArray[np.float64] | None
                   ) -> NDArray[np.float64]:
    """(M, N) distances from each node (host + offset) to each RN; `height_delta` (M, N) is the
    node-minus-RN height difference of a 2D site with heights, added in quadrature."""
    nodes = host[None, :] + offsets_world
    squared = np.sum((nodes[:, None, :] - rn_positions[None, :, :]) ** 2, axis=-1)
    if height_delta is not None:
        squared = squared + height_delta ** 2
    return np.sqrt(squared)


def _on_floor(p: NDArray[np.float64], outline: FloorOutline | None) -> NDArray[np.float64]:
    if outline is None:
        return p
    p = p.copy()
    p[:2] = outline.project(p[:2])[0]
    return p


def weighted_centroid(z: NDArray[np.float64], rn_positions: NDArray[np.float64],
                      offsets_world: NDArray[np.float64], bias: NDArray[np.float64] | None = None,
                      strongest: int | None = None, outline: FloorOutline | None = None
                      ) -> NDArray[np.float64]:
    """Host position (D,) from one epoch's readings z (M, N) (NaN = missing): the power-weighted
    mean of the host positions implied by the `strongest` readings (default D + 1). All NaN
    when the epoch has no reading."""
    D = rn_positions.shape[1]
    corrected = z - bias if bias is not None else z
    nodes, rns = np.nonzero(np.isfinite(corrected))
    if nodes.size == 0:
        return np.full(D, np.nan)
    values = corrected[nodes, rns]
    keep = np.argsort(-values, kind="stable")[:strongest or D + 1]
    nodes, rns, values = nodes[keep], rns[keep], values[keep]
    # Relative to the strongest reading, so 10**(x/10) neither underflows nor overflows.
    weights = 10.0 ** ((values - values.max()) / 10.0)
    implied_host = rn_positions[rns] - offsets_world[nodes]
    return _on_floor(weights @ implied_host / weights.sum(), outline)


def search_box(rn_positions: NDArray[np.float64], outline: FloorOutline | None = None,
               margin: float = DEFAULT_MARGIN_M
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lower and upper corners of the region to search: the outline's bounding box (x, y; the
    anchors' box grown by `margin` for z), else the anchors' bounding box grown by `margin`."""
    lower, upper = rn_positions.min(axis=0) - margin, rn_positions.max(axis=0) + margin
    if outline is not None:
        lower[:2], upper[:2] = outline.bounds()
    return lower, upper


def multilaterate(z: NDArray[np.float64], rn_positions: NDArray[np.float64],
                  offsets_world: NDArray[np.float64], path_loss: PathLossModel,
                  bias: NDArray[np.float64] | None = None,
                  height_delta: NDArray[np.float64] | None = None,
                  outline: FloorOutline | None = None) -> NDArray[np.float64]:
    """Host position (D,) minimising Σ ((z_ij − bias_ij − mean_rss(d_ij)) / σ)² over the readings
    of one epoch, inside `search_box`, then onto the outline. All NaN without readings."""
    D = rn_positions.shape[1]
    corrected = z - bias if bias is not None else z
    mask = np.isfinite(corrected)
    if not mask.any():
        return np.full(D, np.nan)
    lower, upper = search_box(rn_positions, outline)
    x0 = np.clip(weighted_centroid(z, rn_positions, offsets_world, bias), lower, upper)
    observed = corrected[mask]
    sigma = path_loss.sigma

    def residuals(host: NDArray[np.float64]) -> NDArray[np.float64]:
        d = link_distances(host, offsets_world, rn_positions, height_delta)
        return (observed - path_loss.mean_rss(d[mask])) / sigma

    def jacobian(host: NDArray[np.float64]) -> NDArray[np.float64]:
        nodes = host[None, :] + offsets_world
        delta = nodes[:, None, :] - rn_positions[None, :, :]
        d = link_distances(host, offsets_world, rn_positions, height_delta)
        safe = np.maximum(d, 1e-12)
        # ∂d/∂host = (x_i − X_j)/d (the height term does not depend on the host).
        grad = path_loss.slope(d)[..., None] * delta / safe[..., None]
        return -grad[mask] / sigma

    fit = least_squares(residuals, x0, jac=jacobian, bounds=(lower, upper), method="trf")
    return _on_floor(fit.x, outline)
