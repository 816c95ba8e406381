"""Cooperation between formations (beyond the paper): an RSS reading between mobile nodes of two
different formations, fused into both tracks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cofuse.shared.ekf import (
    RobustUpdate,
)
from cofuse.shared.pathloss import PathLossModel
from cofuse.shared.tracking.formation import (
    FormationTracker,
)
from scipy.stats import chi2



@dataclass(frozen=True)
class LinkUpdateReport:
    used: bool
    nis: float

def joint_link_update(a: FormationTracker, node_a: int, b: FormationTracker, node_b: int,
                      t_ns: int, rss_dbm: float, link_model: PathLossModel,
                      robust: RobustUpdate = RobustUpdate(),
                      height_delta: float = 0.0) -> LinkUpdateReport:
    """Fuse one RSS reading between node `node_a` of formation a and `node_b` of formation b.

    Both tracks are predicted to t_ns, then an EKF update runs on the stacked state
    [x_a; x_b] with `h = mean_rss(‖p_a − p_b‖)` (the link model of MN-to-MN links) and
    `H = slope(d)·[uᵀ, 0, −uᵀ, 0]`, u = (p_a − p_b)/d. Approximation: the trackers keep no
    cross-covariance between formations, so the prior is block-diagonal and only the diagonal
    blocks of the updated covariance are kept. This forgets the correlation the update creates,
    which makes repeated links slightly over-confident; with a link as weak as RSS at 6-13 m
    (about 4 m of range error per reading) the effect is small, and it keeps formations
    independent filters that can run in separate processes. The robust rule of the anchors'
    update applies (gate: reject above the χ²(1) quantile; huber: inflate R).

    Nothing changes when either track has not started or t_ns is in either track's past.
    """
    if not (a.started and b.started) or t_ns < a.last_t_ns or t_ns < b.last_t_ns:
        a.counters.links_dropped += 1
        b.counters.links_dropped += 1
        return LinkUpdateReport(False, float("nan"))
    a.advance(t_ns)
    b.advance(t_ns)
    D = a.settings.D
    S_a, S_b = 2 * D, 2 * b.settings.D
    delta = a.node_position(node_a) - b.node_position(node_b)
    d = float(np.sqrt(delta @ delta + height_delta ** 2))
    guarded = max(d, link_model.d_min)
    h = float(link_model.mean_rss(np.array(guarded)))
    slope = float(link_model.slope(np.array(guarded))) if d >= link_model.d_min else 0.0
    H = np.zeros(S_a + S_b)
    H[:D] = slope * delta / guarded
    H[S_a:S_a + D] = -H[:D]
    P = np.zeros((S_a + S_b, S_a + S_b))
    P[:S_a, :S_a] = a.engine.P[0]
    P[S_a:, S_a:] = b.engine.P[0]
    x = np.concatenate([a.engine.x[0], b.engine.x[0]])
    R = link_model.sigma ** 2
    nu = rss_dbm - h
    PH = P @ H
    S = float(H @ PH) + R
    if robust.kind == "gate" and nu * nu / S > chi2.ppf(robust.gate_probability, 1):
        a.counters.links_dropped += 1
        b.counters.links_dropped += 1
        return LinkUpdateReport(False, nu * nu / S)
    if robust.kind == "huber":
        w = 1.0
        for _ in range(robust.iterations):
            s = abs(nu) / np.sqrt(float(H @ PH) + R / w)
            w = 1.0 if s <= robust.huber_k else robust.huber_k / s
        R = R / w
        S = float(H @ PH) + R
    K = PH / S
    x = x + K * nu
    I_KH = np.eye(S_a + S_b) - np.outer(K, H)
    P = I_KH @ P @ I_KH.T + R * np.outer(K, K)
    a.engine.x[0], b.engine.x[0] = x[:S_a], x[S_a:]
    a.engine.P[0], b.engine.P[0] = P[:S_a, :S_a], P[S_a:, S_a:]
    a.keep_on_floor()
    b.keep_on_floor()
    a.counters.link_updates += 1
    b.counters.link_updates += 1
    return LinkUpdateReport(True, nu * nu / S)
