"""RSS readings of links whose length is known, kept in bounded memory, and the model fitted to
them. No transport code: `cofuse calibrate` hands it decoded messages.

Two kinds of link have a known length while the system runs:

- reference node to reference node: CalibrationSamples (ClusterId 0xFC02, via `cofuse ingest`),
  whose `distance_m` comes from the surveyed positions (and heights);
- mobile node to mobile node of one formation: the `peer` readings of an RssBatch (what a node
  heard from its buddies' beacons), at the rigid distance ‖b_i − b_k‖ between their body offsets
  (with their height difference in a site with heights), whatever the carrier's attitude.

Each directed link (transmitter, receiver) keeps its newest `per_link` readings in a ring, so
memory is bounded by the site's links and the fit follows a building whose furniture moves.

The fit is the estimation core's robust log-distance fit (`pathloss.fit_log_distance`) of A, n
and σ to every link, with — by default — a receive offset g_j per reference node, the receive
gain of that RN's radio relative to the site (what the fuser adds to the mean RSS of every
beacon that RN hears). The offsets are fitted by backfitting: A and n are fitted to the readings
with the current offsets removed, then each RN's offset is the median of its readings' residuals,
shrunk towards 0 by m / (m + OFFSET_SHRINK) for an RN with m readings; three passes. The buddy
links, which have no offset, tie A down; without any, the offsets are kept at mean zero.

Why not the core fit's own offsets (one per receiver, mean zero over the receivers)? The buddy
links form a group of nodes apart from the RNs: with a free offset per receiving MN they only
calibrate those offsets and no longer pin A and n at short range, while the RN↔RN links of a
building are all several metres long, where A and n are hard to tell apart. On the simulated
demo site that fit extrapolated A 1 dB low and n 0.1 too small, and doubled the fuser's error.
Here the buddy links share A with the RN↔RN links, so both anchor the curve.

Transmit offsets are not fitted: what the fuser needs is a mobile node's offset *as heard by
reference nodes*, and no link of known length between a mobile and a reference node exists at
run time (`cofuse calibrate-offline` fits those from a recording with ground truth).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from cofuse.shared.messages import CalibrationSamples, MessageError, PathLossModelMsg, RssBatch
from cofuse.shared.pathloss import fit_log_distance
from cofuse.shared.service import Counters
from cofuse.shared.site import Site

RSS_RANGE_DBM = (-120.0, 0.0)
"""SPEC §3: an RSS at or above 0 dBm, or below -120 dBm, is not a reading."""

OFFSET_SHRINK = 20
"""Readings at which an RN's offset counts half: one report (9 readings in a 10-RN site) moves
an RN's offset by less than a third of its residuals' median, so early fits stay close to 0 dB
instead of carrying ±1 dB of noise into every beacon that RN hears."""
OFFSET_PASSES = 3

Offsets = Literal["rx", "none"]


class FitError(ValueError):
    """The samples held cannot give a usable model (yet)."""


@dataclass(frozen=True)
class FitSettings:
    max_range: float | None = None
    """Fit only links up to this length (the paper's "Log model (8.1 m)"); None: all."""
    offsets: Offsets = "rx"
    """"rx": a receive offset per reference node; "none": one A for every link."""


class SampleStore:
    """The newest `per_link` readings of every directed link of known length."""

    def __init__(self, site: Site, per_link: int, counters: Counters) -> None:
        if per_link < 1:
            raise ValueError(f"per_link must be >= 1, got {per_link}")
        self.site = site
        self.per_link = per_link
        self.counters = counters
        # Receivers in site order: RNs, then MNs. The index of a name is its rx offset's.
        self.names = tuple([rn.name for rn in site.reference_nodes]
                           + [mn.name for mn in site.mobile_nodes])
        self._index = {name: i for i, name in enumerate(self.names)}
        self._rns = {rn.name for rn in site.reference_nodes}
        self._formation_of = site.formation_of_node
        self._links: dict[tuple[int, int], deque[tuple[float, float]]] = {}
        self.added_since_fit = 0

    def __len__(self) -> int:
        return sum(len(ring) for ring in self._links.values())

    def add_calibration(self, message: CalibrationSamples) -> int:
        """Take the RN↔RN readings of one report; the number kept."""
        kept = 0
        for tx, rx, distance, rss in zip(message.tx, message.rx, message.distance_m,
                                         message.rss_dbm):
            if tx not in self._rns or rx not in self._rns:
                self.counters.drop("unknown_node", f"calibration link {tx} -> {rx} is not "
                                                   "between reference nodes of the site file")
                continue
            kept += self._add(tx, rx, distance, rss)
        return kept

    def add_peer_readings(self, batch: RssBatch) -> int:
        """Take the MN↔MN readings of one beacon batch (node heard peer); the number kept."""
        kept = 0
        formation = self._formation_of.get(batch.node)
        for peer, rss in zip(batch.peer, batch.peer_rss_dbm):
            if formation is None or self._formation_of.get(peer) is not formation:
                self.counters.drop("unknown_node", f"{batch.node} heard {peer}: not two nodes "
                                                   "of one formation in the site file")
                continue
            distance = self.site.peer_distance(formation.name, formation.nodes.index(peer),
                                               formation.nodes.index(batch.node))
            if distance <= 0:
                self.counters.drop("coincident_nodes", f"{peer} and {batch.node} share a body "
                                                       "offset: the link has no length")
                continue
            kept += self._add(peer, batch.node, distance, rss)
        return kept

    def _add(self, tx: str, rx: str, distance: float, rss: float) -> int:
        if not RSS_RANGE_DBM[0] <= rss < RSS_RANGE_DBM[1]:
            self.counters.drop("out_of_range_rss", f"{rss} dBm on {tx} -> {rx}")
            return 0
        link = (self._index[tx], self._index[rx])
        ring = self._links.get(link)
        if ring is None:
            ring = self._links[link] = deque(maxlen=self.per_link)
        ring.append((distance, rss))
        self.added_since_fit += 1
        return 1

    def fit(self, settings: FitSettings, t_ns: int) -> PathLossModelMsg:
        """The robust fit to every reading held, stamped `t_ns`; FitError when it cannot be
        made (too few readings, all at one distance) or is not physical (RSS rising with
        distance). Either way `added_since_fit` starts again from 0."""
        self.added_since_fit = 0
        distance, rss, receiver = self._readings(settings.max_range)
        if not distance.size:
            raise FitError("no calibration readings (within --max-range) yet")
        offsets = np.zeros(len(self.names))
        receivers = [j for j in np.unique(receiver) if self.names[j] in self._rns]
        anchored_by_buddies = len(receivers) < np.unique(receiver).size
        for _ in range(OFFSET_PASSES if settings.offsets == "rx" else 1):
            try:
                result = fit_log_distance(distance, rss - offsets[receiver], robust=True)
            except ValueError as exc:
                raise FitError(str(exc)) from None
            residual = rss - result.model.mean_rss(distance)
            for j in receivers:
                mine = residual[receiver == j]
                offsets[j] = np.median(mine) * mine.size / (mine.size + OFFSET_SHRINK)
            if anchored_by_buddies:
                continue
            # Only RNs: A and the mean offset are one unknown; keep the offsets' mean at 0 dB.
            offsets[receivers] -= offsets[receivers].mean()
        model = result.model
        if not model.n > 0:
            raise FitError(f"the fit gives a path-loss exponent n = {model.n:.3f}: RSS does not "
                           "fall with distance in these readings")
        rx_offsets = ({self.names[j]: float(offsets[j]) for j in receivers}
                      if settings.offsets == "rx" else {})
        try:
            return PathLossModelMsg(
                t_ns=t_ns, kind="log", A=model.A, n=model.n, sigma=model.sigma, d0=model.d0,
                max_range=settings.max_range, rx_offsets=rx_offsets, n_samples=result.n_samples,
                residual_sigma=result.residual_sigma, fitted_at_ns=t_ns)
        except MessageError as exc:  # a fit no fuser would accept (e.g. σ below 0.1 dB)
            raise FitError(f"the fit is not a usable model: {exc}") from None

    def _readings(self, max_range: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, rss, receiver index) of every reading held, up to max_range metres."""
        distance, rss, receiver = [], [], []
        for (_, rx), ring in self._links.items():
            if ring:
                d, r = zip(*ring)
                distance.extend(d)
                rss.extend(r)
                receiver.extend([rx] * len(ring))
        distance, rss = np.array(distance), np.array(rss)
        receiver = np.array(receiver, dtype=np.intp)
        keep = np.ones(distance.size, bool) if max_range is None else distance <= max_range
        return distance[keep], rss[keep], receiver[keep]
