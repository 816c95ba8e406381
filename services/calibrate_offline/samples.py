"""Calibration samples from a recording with ground truth: every reading of a link whose length
the truth gives (node positions from the truth, the formation geometry and the attitude).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cofuse.shared import geometry
from cofuse.shared.recording.reader import Recording
from cofuse.shared.tracking.attitude import DEFAULT_ATTITUDE_MAX_AGE_NS, AttitudeBuffer


@dataclass(frozen=True)
class AnchorSamples:
    """Readings between a mobile node and a reference node at a known distance."""

    t_ns: np.ndarray
    distance: np.ndarray
    rss: np.ndarray
    rn_index: np.ndarray
    """index into Site.rn_names"""
    mn_index: np.ndarray
    """index into Site.mn_names"""


@dataclass(frozen=True)
class LinkSamples:
    """Readings between mobile nodes of two different formations at a known distance."""

    t_ns: np.ndarray
    distance: np.ndarray
    rss: np.ndarray


@dataclass(frozen=True)
class Samples:
    anchors: AnchorSamples
    links: LinkSamples
    without_truth: int
    """Readings at times the truth does not cover (no distance known)."""
    not_used: int
    """RN-to-RN and same-formation readings (other radios, or not a model of the anchors)."""


def node_positions(recording: Recording, node: str, t_ns: np.ndarray, max_gap_ns: int,
                   attitude_max_age_ns: int = DEFAULT_ATTITUDE_MAX_AGE_NS) -> np.ndarray:
    """(T, D) true positions of mobile node `node` at times t_ns, NaN where unknown: its own
    truth if recorded, else its formation's host truth plus R(attitude)·b_i, with the attitude
    nearest in time (zero attitude when there is none, which is exact for the host)."""
    site = recording.site
    if node in recording.truth:
        return recording.truth[node].at(t_ns, max_gap_ns)
    formation = site.formation_of_node[node]
    track = recording.truth.get(formation.name) or recording.truth.get(formation.nodes[0])
    if track is None:
        return np.full((len(t_ns), site.dim), np.nan)
    host = track.at(t_ns, max_gap_ns)
    i = formation.nodes.index(node)
    if i == 0:
        return host
    buffer = AttitudeBuffer(attitude_max_age_ns, capacity=1 << 30, lag_ns=None)
    for name in formation.nodes:
        if name in recording.attitude:
            a = recording.attitude[name]
            for t, rpy in zip(a.t_ns, a.values):
                buffer.add(name, int(t), *rpy)
    body = site.body_offsets(formation.name)
    out = np.empty_like(host)
    for k, t in enumerate(t_ns):
        fresh = next((f for f in (buffer.nearest(n, int(t)) for n in formation.nodes)
                      if f is not None), None)
        attitude = np.zeros(3) if fresh is None else fresh[0]
        out[k] = host[k] + geometry.world_offsets(body, attitude)[i]
    return out


def collect(recording: Recording, max_gap_ns: int) -> Samples:
    site = recording.site
    table = recording.rss
    n_rn = len(site.reference_nodes)
    names = site.node_names
    formation_of = site.formation_of_node
    rx, tx = table.receiver, table.transmitter
    positions = {node: node_positions(recording, node, table.t_ns, max_gap_ns)
                 for node in site.mn_names}
    anchor = (rx < n_rn) != (tx < n_rn)
    mn = np.where(rx >= n_rn, rx, tx)
    rn = np.where(rx < n_rn, rx, tx)
    both_mobile = (rx >= n_rn) & (tx >= n_rn)
    cross = both_mobile & np.array([formation_of[names[a]].name != formation_of[names[b]].name
                                    if m else False for a, b, m in zip(rx, tx, both_mobile)],
                                   dtype=bool)
    distance = np.full(len(table), np.nan)
    for k in np.flatnonzero(anchor):
        node = names[mn[k]]
        distance[k] = site.link_distance(int(rn[k]), positions[node][k], node)
    for k in np.flatnonzero(cross):
        a, b = names[rx[k]], names[tx[k]]
        delta = positions[a][k] - positions[b][k]
        squared = float(delta @ delta)
        if site.has_heights:
            squared += (site.mn_heights[a] - site.mn_heights[b]) ** 2
        distance[k] = np.sqrt(squared)
    known = np.isfinite(distance)
    a_keep = anchor & known
    l_keep = cross & known
    anchors = AnchorSamples(table.t_ns[a_keep], distance[a_keep], table.rss_dbm[a_keep],
                            rn[a_keep], mn[a_keep] - n_rn)
    links = LinkSamples(table.t_ns[l_keep], distance[l_keep], table.rss_dbm[l_keep])
    without_truth = int(np.count_nonzero((anchor | cross) & ~known))
    return Samples(anchors, links, without_truth, int(np.count_nonzero(~(anchor | cross))))
