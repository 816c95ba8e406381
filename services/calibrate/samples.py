"""RSS readings of links whose length is known, kept in bounded memory, and the model fitted to
them. No transport code: `cofuse calibrate` hands it decoded messages.

Two kinds of link have a known length while the system runs:

- reference node to reference node: CalibrationSamples (ClusterId 0xFC02, via `cofuse ingest`),
  whose length is the distance between the two RNs' surveyed positions (and heights);
- mobile node to mobile node of one formation: the `peer` readings of an RssBatch (what a node
  heard from its buddies' beacons), at the rigid distance ‖b_i − b_k‖ between their body offsets,
  whatever the carrier's attitude.

Each directed link (transmitter, receiver) keeps its newest `per_link` readings in a ring, so
memory is bounded by the site's links and the fit follows a building whose furniture moves.

What a reading must pass to be kept (each refusal is counted by reason in Health and logged
once), so that readings nobody measured cannot take the model over (issue 9: 36,000 forged
RN↔RN readings in 10 messages made the service fit A = −20.2 dBm, σ = 0.15 dB, and refuse every
honest fit after it):

- `unknown_gateway` — a gateway the site file does not list (a site file without gateways takes
  any); `unknown_node` — a node, or a pair of nodes, with no link of known length;
- `distance_mismatch` — a CalibrationSamples distance more than DISTANCE_TOLERANCE_M from the
  surveyed one: the sender has another geometry (or made it up), and this service fits against
  its own site file;
- `out_of_range_rss` — not in [-120, 0) dBm;
- `duplicate_link` — a link a message already had: a report is one reading per link, so one
  message adds at most one reading to each link whatever its size;
- `rate_limited` — more than `link_rate` readings a second (a token bucket of LINK_BURST) from
  one gateway on one link, in this host's receive time. Beacons come at 10 Hz and an RN hears
  another at most as often, so the default 20/s never touches honest traffic, while a flood
  adds at most 20 readings a second to a link instead of filling its ring at once; with the
  ring's 500 and the robust fit below, a burst cannot outweigh the readings already held.

Readings that contradict the geometry *statistically* are the fit's business: it is an
M-estimate (Huber, then Tukey's bisquare with c = 3 times the MAD-based scale), in which a
reading further than 3 robust standard deviations from the curve has no weight at all; the fit
reports how many it gave up on (`outliers`, counted against the model's σ). A link whose newest readings jump away from
its earlier ones (the median of its last 5 more than 4 robust standard deviations, and at least
6 dB, from that of the 30 before: JUMP_*) counts a jump (`rss_jumps`); the receiving node is
flagged and named in the log the first time (`jumping_nodes` is how many are), since an RN that
was moved, covered or broken shifts every link it hears. Jumps are kept: a real change must
reach the model.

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

The readings held can be taken out (`snapshot`) and put back (`restore`) so a restarted service
goes on from them (services/calibrate/state.py keeps them on disk).
"""

from __future__ import annotations

import itertools
import logging
from collections import deque
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np
from cofuse.shared.messages import (
    CalibrationSamples,
    MessageError,
    PathLossModelMsg,
    RssBatch,
)
from cofuse.shared.pathloss import BISQUARE_C, fit_log_distance
from cofuse.shared.service import Counters
from cofuse.shared.site import Site

log = logging.getLogger("cofuse.calibrate")

RSS_RANGE_DBM = (-120.0, 0.0)
"""SPEC §3: an RSS at or above 0 dBm, or below -120 dBm, is not a reading."""

OFFSET_SHRINK = 20
"""Readings at which an RN's offset counts half: one report (9 readings in a 10-RN site) moves
an RN's offset by less than a third of its residuals' median, so early fits stay close to 0 dB
instead of carrying ±1 dB of noise into every beacon that RN hears."""
OFFSET_PASSES = 3

DISTANCE_TOLERANCE_M = 0.01
"""A surveyed position is good to about a centimetre; a reported distance further from the site
file's is another geometry."""
DEFAULT_LINK_RATE = 20.0
"""Readings a second one gateway may add to one link: twice the 10 Hz beacon rate."""
LINK_BURST = 2
"""Readings a link may take at once above its rate: two beacon rounds that a network hiccup
delivers together. Each reading a burst adds biases the fit as much as an honest one pulls it
back, so this is kept small."""
JUMP_RECENT = 5
JUMP_HISTORY = 30
JUMP_K = 4.0
JUMP_FLOOR_DB = 6.0
"""A link jumps when the median of its last JUMP_RECENT readings is more than JUMP_K robust
standard deviations of the JUMP_HISTORY readings before them (and at least JUMP_FLOOR_DB) from
their median. On whole-dB readings with Gaussian noise that happens at fewer than 1 reading in
50,000 for σ ≤ 3 dB and about 1 in 20,000 for σ = 6-8 dB, while a radio that was moved, covered
or broke shifts its links by 6-20 dB and is flagged after three readings."""
MAD_TO_SIGMA = 1.4826

Offsets = Literal["rx", "none"]


class FitError(ValueError):
    """The samples held cannot give a usable model (yet)."""


@dataclass(frozen=True)
class FitSettings:
    max_range: float | None = None
    """Fit only links up to this length (the paper's "Log model (8.1 m)"); None: all."""
    offsets: Offsets = "rx"
    """"rx": a receive offset per reference node; "none": one A for every link."""


class SavedLink(msgspec.Struct, forbid_unknown_fields=True):
    """The readings held of one directed link, oldest first."""

    tx: str
    rx: str
    distance_m: Annotated[float, msgspec.Meta(gt=0)]
    rss_dbm: list[float]


class SavedSamples(msgspec.Struct, forbid_unknown_fields=True):
    """What `SampleStore.snapshot` gives and `restore` takes (the calibration state's samples)."""

    site: str
    links: list[SavedLink]
    schema: int = 1


@dataclass
class _Link:
    tx: str
    rx: str
    distance: float
    rss: deque[float]


class _TokenBucket:
    """`rate` tokens a second up to `burst`; one per reading."""

    __slots__ = ("tokens", "last")

    def __init__(self, burst: float, now: float) -> None:
        self.tokens = burst
        self.last = now

    def take(self, rate: float, burst: float, now: float) -> bool:
        self.tokens = min(burst, self.tokens + (now - self.last) * rate)
        self.last = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def _robust_sigma(values: np.ndarray) -> float:
    return float(MAD_TO_SIGMA * np.median(np.abs(values - np.median(values))))


class SampleStore:
    """The newest `per_link` readings of every directed link of known length.

    Messages come with the time they were received (`received_s`, seconds on a monotonic
    clock: when the Zenoh callback had them, so a busy main loop does not bunch them up), which
    is what the rate limit counts in."""

    def __init__(self, site: Site, per_link: int, counters: Counters, *,
                 link_rate: float = DEFAULT_LINK_RATE) -> None:
        if per_link < 1:
            raise ValueError(f"per_link must be >= 1, got {per_link}")
        if not link_rate > 0:
            raise ValueError(f"link_rate must be > 0, got {link_rate}")
        self.site = site.site
        self.per_link = per_link
        self.link_rate = link_rate
        self.counters = counters
        # Receivers in site order: RNs, then MNs. The index of a name is its rx offset's.
        self.names = tuple([rn.name for rn in site.reference_nodes]
                           + [mn.name for mn in site.mobile_nodes])
        self._index = {name: i for i, name in enumerate(self.names)}
        self._rns = {rn.name for rn in site.reference_nodes}
        self._formation_of = site.formation_of_node
        self._gateways = {g.name for g in site.gateways}
        self._length = _link_lengths(site)
        self._links: dict[tuple[int, int], _Link] = {}
        self._buckets: dict[tuple[str, tuple[int, int]], _TokenBucket] = {}
        self._jumping: set[str] = set()
        self.added_since_fit = 0

    def __len__(self) -> int:
        return sum(len(link.rss) for link in self._links.values())

    @property
    def capacity(self) -> int:
        """The most readings the store can hold: `per_link` on every link of known length."""
        return self.per_link * len(self._length)

    def add_calibration(self, message: CalibrationSamples, received_s: float) -> int:
        """Take the RN↔RN readings of one report; the number kept."""
        if not self._gateway_known(message.gateway):
            return 0
        seen: set[tuple[str, str]] = set()
        kept = 0
        for tx, rx, distance, rss in zip(message.tx, message.rx, message.distance_m,
                                         message.rss_dbm):
            if tx not in self._rns or rx not in self._rns:
                self.counters.drop("unknown_node", f"calibration link {tx} -> {rx} is not "
                                                   "between reference nodes of the site file")
                continue
            length = self._length.get((tx, rx))
            if length is None:
                self.counters.drop("coincident_nodes", f"{tx} and {rx} are surveyed at one "
                                                       "position: the link has no length")
                continue
            if abs(distance - length) > DISTANCE_TOLERANCE_M:
                self.counters.drop("distance_mismatch",
                                   f"{message.gateway} reports {tx} -> {rx} as {distance:g} m; "
                                   f"the site file surveys it at {length:g} m")
                continue
            kept += self._add(message.gateway, tx, rx, rss, seen, received_s)
        return kept

    def add_peer_readings(self, batch: RssBatch, received_s: float) -> int:
        """Take the MN↔MN readings of one beacon batch (node heard peer); the number kept."""
        if batch.peer and not self._gateway_known(batch.gateway):
            return 0
        seen: set[tuple[str, str]] = set()
        kept = 0
        formation = self._formation_of.get(batch.node)
        for peer, rss in zip(batch.peer, batch.peer_rss_dbm):
            if formation is None or self._formation_of.get(peer) is not formation:
                self.counters.drop("unknown_node", f"{batch.node} heard {peer}: not two nodes "
                                                   "of one formation in the site file")
                continue
            if (peer, batch.node) not in self._length:
                self.counters.drop("coincident_nodes", f"{peer} and {batch.node} share a body "
                                                       "offset: the link has no length")
                continue
            kept += self._add(batch.gateway, peer, batch.node, rss, seen, received_s)
        return kept

    def _gateway_known(self, gateway: str) -> bool:
        if not self._gateways or gateway in self._gateways:
            return True
        self.counters.drop("unknown_gateway", f"readings from gateway {gateway!r}, which the "
                                              "site file does not list")
        return False

    def _add(self, gateway: str, tx: str, rx: str, rss: float, seen: set[tuple[str, str]],
             now: float) -> int:
        if not RSS_RANGE_DBM[0] <= rss < RSS_RANGE_DBM[1]:
            self.counters.drop("out_of_range_rss", f"{rss} dBm on {tx} -> {rx}")
            return 0
        if (tx, rx) in seen:
            self.counters.drop("duplicate_link", f"a message from {gateway} has {tx} -> {rx} "
                                                 "more than once; one reading per link is kept")
            return 0
        seen.add((tx, rx))
        key = (self._index[tx], self._index[rx])
        # A site without gateways takes any: then all senders share one bucket per link, so a
        # made-up gateway name cannot buy more readings (nor more buckets in memory).
        bucket_key = (gateway if self._gateways else "", key)
        bucket = self._buckets.get(bucket_key)
        if bucket is None:
            bucket = self._buckets[bucket_key] = _TokenBucket(LINK_BURST, now)
        if not bucket.take(self.link_rate, LINK_BURST, now):
            self.counters.drop("rate_limited", f"{gateway} sends {tx} -> {rx} faster than "
                                               f"{self.link_rate:g} readings a second")
            return 0
        link = self._links.get(key)
        if link is None:
            link = self._links[key] = _Link(tx, rx, self._length[(tx, rx)],
                                            deque(maxlen=self.per_link))
        link.rss.append(rss)
        self._check_jump(link)
        self.added_since_fit += 1
        return 1

    def _check_jump(self, link: _Link) -> None:
        if len(link.rss) < JUMP_RECENT + JUMP_HISTORY:
            return
        window = np.fromiter(itertools.islice(reversed(link.rss), JUMP_RECENT + JUMP_HISTORY),
                             float)
        recent, history = np.median(window[:JUMP_RECENT]), window[JUMP_RECENT:]
        before = np.median(history)
        if abs(recent - before) <= max(JUMP_K * _robust_sigma(history), JUMP_FLOOR_DB):
            return
        self.counters.add("rss_jumps")
        if link.rx not in self._jumping:
            self._jumping.add(link.rx)
            self.counters.set("jumping_nodes", len(self._jumping))
            log.warning("%s's readings jump: its last %d readings of %s have a median of %.1f "
                        "dBm, %+.1f dB from the %d before them; was it moved, covered or "
                        "broken? Further jumps are only counted (rss_jumps)", link.rx,
                        JUMP_RECENT, link.tx, recent, recent - before, JUMP_HISTORY)

    def snapshot(self) -> SavedSamples:
        """Every reading held, link by link, oldest first."""
        return SavedSamples(site=self.site, links=[
            SavedLink(tx=link.tx, rx=link.rx, distance_m=link.distance, rss_dbm=list(link.rss))
            for link in self._links.values() if link.rss])

    def restore(self, saved: SavedSamples) -> int:
        """Put back the readings of a snapshot, the newest `per_link` of each link; the number
        put back. Links this site does not have at that length any more (a node removed or
        resurveyed) are left out and counted (`restored_links_dropped`); readings outside
        [-120, 0) dBm are left out. Restored readings do not count towards `added_since_fit`."""
        if saved.site != self.site:
            self.counters.drop("restored_links_dropped", f"the saved samples are of site "
                                                         f"{saved.site!r}, not {self.site!r}",
                               n=len(saved.links))
            return 0
        before = len(self)
        for entry in saved.links:
            length = self._length.get((entry.tx, entry.rx))
            if length is None or abs(entry.distance_m - length) > DISTANCE_TOLERANCE_M:
                self.counters.drop("restored_links_dropped",
                                   f"saved link {entry.tx} -> {entry.rx} at {entry.distance_m:g} "
                                   "m is not a link of that length in the site file")
                continue
            key = (self._index[entry.tx], self._index[entry.rx])
            link = self._links.get(key)
            if link is None:
                link = self._links[key] = _Link(entry.tx, entry.rx, length,
                                                deque(maxlen=self.per_link))
            link.rss.extend(rss for rss in entry.rss_dbm
                            if RSS_RANGE_DBM[0] <= rss < RSS_RANGE_DBM[1])
        return len(self) - before

    def fit(self, settings: FitSettings, t_ns: int) -> PathLossModelMsg:
        """The robust fit to every reading held, stamped `t_ns`; FitError when it cannot be
        made (too few readings, all at one distance) or is not physical (RSS rising with
        distance). Either way `added_since_fit` starts again from 0. Sets the `outliers`
        counter to the readings the fit gave no weight."""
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
        self.counters.set("outliers", int(np.count_nonzero(
            np.abs(rss - offsets[receiver] - model.mean_rss(distance)) > BISQUARE_C * model.sigma)))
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
        for (_, rx), link in self._links.items():
            if max_range is None or link.distance <= max_range:
                distance.extend([link.distance] * len(link.rss))
                rss.extend(link.rss)
                receiver.extend([rx] * len(link.rss))
        return np.array(distance), np.array(rss), np.array(receiver, dtype=np.intp)


def _link_lengths(site: Site) -> dict[tuple[str, str], float]:
    """(transmitter, receiver) -> length of every directed link whose length is known: RN to RN
    (surveyed positions) and MN to MN of one formation (body offsets), with the height difference
    in a site with heights; coincident pairs have no length and are left out."""
    lengths: dict[tuple[str, str], float] = {}
    rns = site.reference_nodes
    for i, a in enumerate(rns):
        for k, b in enumerate(rns):
            if i != k and (d := site.rn_distance(i, k)) > 0:
                lengths[(a.name, b.name)] = d
    for formation in site.formations:
        for i, a in enumerate(formation.nodes):
            for k, b in enumerate(formation.nodes):
                if i != k and (d := site.peer_distance(formation.name, i, k)) > 0:
                    lengths[(a, b)] = d
    return lengths
