"""Per-formation tracking shared by the live fuser (`cofuse fuse`) and `cofuse track`: beacon
rounds into epochs, attitude nearest in time, the path-loss model in force, and one EKF track per
formation. No transport code: the live fuser feeds it decoded messages in arrival order, `cofuse
track` feeds it a recording in time order, and both get the same estimates from the same
inputs, bit for bit, because every choice here is a function of message time, never of when a
message happened to arrive (see `EpochAssembler` for attitude, `ModelSchedule` for models).

The loop, in either program:

    assembler = EpochAssembler(formation, nodes, rn_names, attitude_buffer)
    tracker = FormationTracker(settings, rn_positions, body_offsets, path_loss, bias)
    for message in messages:                      # in message-time order
        if attitude:  attitude_buffer.add(node, t_ns, roll, pitch, yaw)
                      epochs = assembler.release(t_ns)   # the attitude clock
        if model:     models.add(model, model.in_force_from_ns)
        if rss batch: epochs = assembler.add(batch)
        for epoch in epochs:
            model = models.at(epoch.t_ns)         # None: no model yet, the epoch is dropped
            tracker.use_model(model, rn_names, nodes)
            estimate = tracker.step(epoch)        # None when dropped
    for epoch in assembler.flush(): ...

Optional cooperation between formations (beyond the paper): `joint_link_update` fuses an RSS
reading between mobile nodes of two different formations into both tracks.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from cofuse.shared import geometry, pathloss
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterSettings,
    RobustUpdate,
    RssMeasurementModel,
    initial_state,
    position_slice,
    velocity_slice,
)
from cofuse.shared.messages import Estimate, PathLossModelMsg
from cofuse.shared.pathloss import D_MIN, PathLossModel

Array = NDArray[np.float64]

SEQ_MODULUS = 1 << 16
"""Beacon sequence numbers are u16 on the coordinator's wire (SPEC §3) and wrap."""

DEFAULT_ATTITUDE_MAX_AGE_NS = 500_000_000
"""An attitude sample further than 0.5 s from an epoch is stale: a walker turns about 45° in
0.5 s at most, which moves a node 0.5 m from the host by 0.4 m — the most we tolerate."""

DEFAULT_RESTART_AFTER_NS = 5_000_000_000
"""A formation silent for longer than 5 s starts a new track: in that time a walker may have
gone 3-5 m anywhere, so its old velocity only misleads, and a constant-velocity prediction over
minutes leaves a covariance so large that the first update is numerically meaningless."""

MAX_FORWARD_STEP_NS = 60_000_000_000
"""A round more than 60 s after the formation's last update is a clock outlier (a gateway stamping
one frame far in the future) until the next round confirms the new time base: fusing it would
move the track's time there and drop every genuine round after it as older. Longer than any
restart gap worth bridging, far shorter than a clock error that would freeze a track."""

DEFAULT_ATTITUDE_CAPACITY = 512
"""Samples kept per node: 5 s of a 100 Hz IMU, far more than a round waits for its attitude (at
most the maximum age in message time, see EpochAssembler)."""


def seq_newer(a: int, b: int) -> bool:
    """True when sequence number `a` comes after `b` (serial-number arithmetic modulo 2^16)."""
    return 0 < (a - b) % SEQ_MODULUS < SEQ_MODULUS // 2


@dataclass(frozen=True)
class Epoch:
    """One beacon round of one formation: every node's readings of every RN.

    `z` (M, N) dBm, NaN = not heard. `attitude` (M, 3) roll/pitch/yaw in radians per node, row 0
    being the carrier's attitude used for the geometry (see `EpochAssembler`), or None when the
    formation never had one. `attitude_stale` is True when no sample was within the maximum age
    (the last known or zero attitude was used, or none exists); `attitude_age_ns` is |t − t_sample|
    of the carrier attitude, -1 when none.
    """

    formation: str
    t_ns: int
    beacon_seq: int
    z: Array
    attitude: Array | None
    attitude_stale: bool
    attitude_age_ns: int

    @property
    def carrier_attitude(self) -> Array:
        return np.zeros(3) if self.attitude is None else self.attitude[0]


class AttitudeBuffer:
    """Recent attitude samples per mobile node, for lookups nearest in time.

    Bounded (`capacity` samples per node, the oldest dropped first) and tolerant of samples that
    arrive out of order. `nearest` only answers within `max_age_ns` of the asked time.
    """

    def __init__(self, max_age_ns: int = DEFAULT_ATTITUDE_MAX_AGE_NS,
                 capacity: int = DEFAULT_ATTITUDE_CAPACITY) -> None:
        if max_age_ns < 0 or capacity < 1:
            raise ValueError(f"need max_age_ns >= 0 and capacity >= 1, got {max_age_ns}, "
                             f"{capacity}")
        self.max_age_ns = int(max_age_ns)
        self.capacity = int(capacity)
        self._times: dict[str, list[int]] = {}
        self._values: dict[str, list[tuple[float, float, float]]] = {}
        self.rejected = 0
        """Samples with a non-finite angle, dropped."""

    def add(self, node: str, t_ns: int, roll: float, pitch: float, yaw: float) -> None:
        if not np.all(np.isfinite((roll, pitch, yaw))):
            self.rejected += 1
            return
        times = self._times.setdefault(node, [])
        values = self._values.setdefault(node, [])
        at = bisect.bisect_right(times, t_ns)
        times.insert(at, int(t_ns))
        values.insert(at, (float(roll), float(pitch), float(yaw)))
        if len(times) > self.capacity:
            del times[0], values[0]

    def knows(self, node: str) -> bool:
        return bool(self._times.get(node))

    def has_sample_from(self, node: str, t_ns: int) -> bool:
        """Whether a sample of `node` at or after t_ns has arrived: then, the node's samples
        arriving in time order, both samples bracketing t_ns are in the buffer."""
        times = self._times.get(node)
        return bool(times) and times[-1] >= t_ns

    def nearest(self, node: str, t_ns: int) -> tuple[Array, int] | None:
        """(roll, pitch, yaw) of the sample nearest to t_ns among the two that bracket it (the
        latest before t_ns and the first at or after it) and its age |t − t_sample|, or None
        when neither is within the maximum age. A tie goes to the earlier sample."""
        times = self._times.get(node)
        if not times:
            return None
        at = bisect.bisect_left(times, t_ns)
        best = None
        for i in (at - 1, at):
            if 0 <= i < len(times):
                age = abs(t_ns - times[i])
                if best is None or age < best[1]:
                    best = (i, age)
        i, age = best
        if age > self.max_age_ns:
            return None
        return np.array(self._values[node][i]), age


class BeaconBatch(Protocol):
    """What the assembler reads from an RSS batch; messages.RssBatch has these fields."""

    t_ns: int
    formation: str
    node: str
    beacon_seq: int
    rn: list[str]
    rss_dbm: list[float]


@dataclass
class AssemblerCounters:
    """Inputs the assembler dropped, by reason."""

    unknown_node: int = 0
    unknown_rn: int = 0
    bad_reading: int = 0
    duplicate_batch: int = 0
    late_batch: int = 0
    partial_epochs: int = 0


class EpochAssembler:
    """Groups the per-node RSS batches of one formation's beacon rounds into Epochs.

    A round is the batches with one `beacon_seq`. It closes as soon as every node reported, or —
    incomplete, missing nodes all NaN — when a batch of a newer round arrives, or on `close()`
    (the live fuser closes an idle round after a timeout) or `flush()`. Batches of a round
    already closed or older are late and dropped; a second batch of a node within one round is
    dropped. The epoch's time t is the latest batch time of its round (when its last reading was
    taken).

    A closed round waits for its attitude before it is released as an Epoch: until every node
    of the formation that has an IMU (has ever delivered a sample) has delivered one at or after
    t. Each node's samples arrive in time order, so the two samples bracketing t are then known,
    and the choice below is a function of message time only: the same for a live fuser, whose
    RSS and attitude arrive on separate threads in any interleaving, and for `cofuse track`,
    which reads them sorted. A round also stops waiting (a node's IMU went quiet) once the
    attitude clock — `release`'s `clock_ns`, the newest attitude sample time seen from any node
    — is past t + the buffer's maximum age: a sample of the quiet node arriving later could only
    be fresh if it was delayed that much behind the other IMUs' samples. And it stops waiting on
    `release_all()` / `flush()` (the live fuser's bounded wall-clock wait when no IMU reports at
    all, and the end of a stream). These two are the only paths on which a live fuser can differ
    from an offline run: a sample still in flight then is missed. Rounds are released in the
    order they closed.

    Attitude rule, at release: each node gets the sample nearest to the epoch time among the two
    bracketing it, within the buffer's maximum age. The carrier attitude (row 0, which the
    geometry uses) is the host's, else the first node's in formation order that has one — the
    carrier is rigid, so every node's IMU sees the same attitude. When no node has a fresh
    sample the epoch is flagged stale and uses the formation's last carrier attitude, else zeros
    (level, facing +x); nodes without a fresh sample of their own get the carrier attitude.
    Without any attitude ever seen for the formation, `attitude` is None (a one-node formation
    needs none).
    """

    def __init__(self, formation: str, nodes: Sequence[str], rn_names: Sequence[str],
                 attitude: AttitudeBuffer | None = None) -> None:
        self.formation = formation
        self.nodes = tuple(nodes)
        self.rn_names = tuple(rn_names)
        self._node_index = {name: i for i, name in enumerate(self.nodes)}
        self._rn_index = {name: j for j, name in enumerate(self.rn_names)}
        self.attitude = attitude
        self.counters = AssemblerCounters()
        self._seq: int | None = None
        self._closed_seq: int | None = None
        self._t_ns = 0
        self._z = np.full((len(self.nodes), len(self.rn_names)), np.nan)
        self._reported: set[int] = set()
        self._held: deque[tuple[int, int, Array]] = deque()
        """Closed rounds waiting for their attitude: (t_ns, beacon_seq, z), oldest first."""
        self._last_carrier: Array | None = None

    @property
    def held(self) -> int:
        """Closed rounds waiting for their attitude."""
        return len(self._held)

    def add(self, batch: BeaconBatch) -> list[Epoch]:
        """Take one batch; the epochs released (rounds it closed whose attitude is known)."""
        node = self._node_index.get(batch.node)
        if node is None or batch.formation != self.formation:
            self.counters.unknown_node += 1
            return []
        seq = int(batch.beacon_seq) % SEQ_MODULUS
        if self._seq is None:
            if self._closed_seq is not None and not seq_newer(seq, self._closed_seq):
                self.counters.late_batch += 1
                return []
            self._seq = seq
        elif seq != self._seq:
            if not seq_newer(seq, self._seq):
                self.counters.late_batch += 1
                return []
            self._close()
            self._seq = seq
        if node in self._reported:
            self.counters.duplicate_batch += 1
            return self.release()
        self._reported.add(node)
        self._t_ns = max(self._t_ns, int(batch.t_ns))
        for rn, rss in zip(batch.rn, batch.rss_dbm):
            j = self._rn_index.get(rn)
            if j is None:
                self.counters.unknown_rn += 1
            elif not np.isfinite(rss) or not -120.0 <= rss < 0.0:
                self.counters.bad_reading += 1
            else:
                self._z[node, j] = rss
        if len(self._reported) == len(self.nodes):
            self._close()
        return self.release()

    def release(self, clock_ns: int | None = None) -> list[Epoch]:
        """The held rounds whose attitude is now known, or — with the attitude clock `clock_ns`
        (the newest attitude sample time) past their time by more than the maximum attitude age
        — that waited long enough."""
        out = []
        while self._held and self._settled(self._held[0][0], clock_ns):
            out.append(self._epoch(*self._held.popleft()))
        return out

    def release_all(self) -> list[Epoch]:
        """Every held round, with whatever attitude has arrived."""
        out = [self._epoch(*held) for held in self._held]
        self._held.clear()
        return out

    def close(self) -> list[Epoch]:
        """Close the open round, if any, however incomplete; the epochs released."""
        if self._seq is not None:
            self._close()
        return self.release()

    def flush(self) -> list[Epoch]:
        """Close the open round and release every round (the end of a stream)."""
        if self._seq is not None:
            self._close()
        return self.release_all()

    def _close(self) -> None:
        if len(self._reported) < len(self.nodes):
            self.counters.partial_epochs += 1
        self._held.append((self._t_ns, self._seq, self._z))
        self._closed_seq = self._seq
        self._seq = None
        self._t_ns = 0
        self._z = np.full_like(self._z, np.nan)
        self._reported = set()

    def _settled(self, t_ns: int, clock_ns: int | None) -> bool:
        buffer = self.attitude
        if buffer is None:
            return True
        if clock_ns is not None and clock_ns > t_ns + buffer.max_age_ns:
            return True
        return all(buffer.has_sample_from(n, t_ns) for n in self.nodes if buffer.knows(n))

    def _epoch(self, t_ns: int, seq: int, z: Array) -> Epoch:
        attitude, stale, age = self._attitude_at(t_ns)
        return Epoch(self.formation, t_ns, seq, z, attitude, stale, age)

    def _attitude_at(self, t_ns: int) -> tuple[Array | None, bool, int]:
        buffer = self.attitude
        if buffer is None or not any(buffer.knows(n) for n in self.nodes):
            return None, True, -1
        fresh = [buffer.nearest(n, t_ns) for n in self.nodes]
        carrier = next((f for f in fresh if f is not None), None)
        if carrier is None:
            last = self._last_carrier
            fallback = np.zeros(3) if last is None else last
            return np.tile(fallback, (len(self.nodes), 1)), True, -1
        self._last_carrier = carrier[0]
        rows = np.array([f[0] if f is not None else carrier[0] for f in fresh])
        rows[0] = carrier[0]
        return rows, False, int(carrier[1])


class ModelSchedule:
    """The path-loss models of a run and the time from which each applies.

    `add(model, from_ns)` in the order the models became known (newer fits later); `at(t_ns)` is
    the model for a beacon round at t_ns: the last added whose start is at or before t_ns, or
    None before the first one starts. So a refit applies to the rounds from its start on and the
    previous model to the rounds before, whenever either reached the fuser — the same switch
    live and offline. A model in force for the whole run starts at 0.
    """

    def __init__(self) -> None:
        self._entries: list[tuple[int, PathLossModelMsg]] = []

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, model: PathLossModelMsg, from_ns: int) -> None:
        self._entries.append((int(from_ns), model))

    def at(self, t_ns: int) -> PathLossModelMsg | None:
        for from_ns, model in reversed(self._entries):
            if from_ns <= t_ns:
                return model
        return None

    def forget_before(self, t_ns: int) -> None:
        """Drop the models that no round at or after t_ns can use (bounds a long run's list)."""
        for k in range(len(self._entries) - 1, -1, -1):
            if self._entries[k][0] <= t_ns:
                del self._entries[:k]
                return


class FloorOutline:
    """The polygon of the floor where carriers can be (x, y), and the projection onto it.

    RSS readings that are all weaker than the model expects (a body or a wall in the way) pull
    an estimate away from every anchor, out of the building, where nothing stops it. Knowing the
    floor, the tracker moves such an estimate to the nearest point of the outline ("estimate
    projection", D. Simon, IET Control Theory Appl. 4(8), 2010, with the identity weighting) and
    removes the outward part of its velocity. The covariance is left as it is: the projection
    corrects the mean, and the next readings are still weighted with the filter's uncertainty.
    """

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


class SlantRangeMeasurementModel(RssMeasurementModel):
    """RSS readings of a 2D site whose nodes sit at known heights: the link distance is the
    slant range `sqrt(‖x_i − X_j‖² + Δh_ij²)`, Δh_ij (M, N) the node's height minus the RN's.

    A tag on a robot's mast or a lanyard keeps its height, so tracking x, y with the true slant
    range beats both ignoring the heights (every short link then reads as too close) and a 3D
    filter whose height is barely observable when the anchors are at similar heights. The
    Jacobian w.r.t. the horizontal host position is `slope(d)·(x_i − X_j)/d` with the slant d.
    Absolute RSS only (no DRSS).
    """

    def __init__(self, rn_positions: ArrayLike, path_loss: PathLossModel,
                 bias: ArrayLike | None, height_delta: ArrayLike) -> None:
        super().__init__(rn_positions, path_loss, bias)
        self.height_delta = np.array(height_delta, dtype=np.float64)
        if self.height_delta.ndim != 2 or self.height_delta.shape[1] != self.N:
            raise ValueError(f"height_delta must be (M, {self.N}), got {self.height_delta.shape}")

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


@dataclass(frozen=True)
class TrackEstimate:
    """The state of one formation after fusing one epoch."""

    formation: str
    t_ns: int
    position: Array
    velocity: Array
    covariance: Array
    node_positions: Array
    used: int
    rejected: int
    nis: float
    attitude_stale: bool
    attitude_age_ns: int

    def to_message(self, nodes: Sequence[str]) -> Estimate:
        """The wire Estimate the live fuser publishes."""
        return Estimate(t_ns=self.t_ns, formation=self.formation,
                        position=self.position.tolist(), velocity=self.velocity.tolist(),
                        covariance=self.covariance.ravel().tolist(),
                        covariance_dim=self.covariance.shape[0], node=list(nodes),
                        node_position=self.node_positions.tolist(), readings_used=self.used,
                        readings_rejected=self.rejected, attitude_age_ns=self.attitude_age_ns,
                        attitude_stale=self.attitude_stale)


@dataclass
class TrackerCounters:
    epochs: int = 0
    """Epochs fused."""
    dropped_old: int = 0
    """Epochs older than the last update, dropped (time only moves forward in a filter)."""
    silent: int = 0
    """Epochs without a single usable reading (nothing to fuse)."""
    restarts: int = 0
    """Tracks started afresh after a silence longer than `restart_after_ns`."""
    future_timestamp: int = 0
    """Epochs more than `max_forward_step_ns` after the last update, not fused (see `step`)."""
    diverged: int = 0
    """Updates whose state or covariance came out non-finite: not reported, track restarted."""
    projected: int = 0
    """Updates whose estimate left the floor outline and was moved back onto it."""
    link_updates: int = 0
    links_dropped: int = 0


class FormationTracker:
    """One formation's EKF track: started from the first epoch with readings
    (`ekf.initial_state`, a weighted centroid with a 3 m / 1 m/s prior, then updated with that
    epoch), advanced by the time between epochs from their timestamps, updated by the
    BatchedEngine with the attitude's world offsets. Deterministic: the same epochs give
    bit-identical estimates.

    `height_delta` (M, N): node heights minus RN heights, for a 2D site with heights (slant
    ranges). After a silence longer than `restart_after_ns` the track starts afresh from the
    epoch's readings. With an `outline`, the host estimate is kept on the floor (FloorOutline).
    The engine is a one-formation BatchedEngine (K = 1): formations report at their own
    times and with their own per-node offsets, which one shared measurement model cannot hold.

    Two guards keep one bad input from ending a track. An epoch more than `max_forward_step_ns`
    after the last update is not fused but held as a candidate time base: if the next epoch is
    within that bound of it, the clock really moved (a long outage) and that epoch is fused,
    restarting the track; otherwise the candidate was an outlier. Either way the candidate is
    counted in `future_timestamp`. An update whose state or covariance is not finite is counted
    in `diverged`, not reported, and the next epoch starts a fresh track.
    """

    def __init__(self, settings: FilterSettings, rn_positions: ArrayLike, body_offsets: ArrayLike,
                 path_loss: PathLossModel, bias: ArrayLike | None = None, *,
                 height_delta: ArrayLike | None = None, formation: str = "",
                 restart_after_ns: int = DEFAULT_RESTART_AFTER_NS,
                 max_forward_step_ns: int = MAX_FORWARD_STEP_NS,
                 outline: FloorOutline | None = None) -> None:
        self.settings = settings
        self.max_forward_step_ns = int(max_forward_step_ns)
        self._candidate_t_ns: int | None = None
        """The time of the last epoch held back as too far ahead, until the next epoch."""
        self.outline = outline
        self.restart_after_ns = int(restart_after_ns)
        self.formation = formation
        self.rn_positions = np.array(rn_positions, dtype=np.float64)
        self.body_offsets = np.array(body_offsets, dtype=np.float64)
        if self.body_offsets.ndim != 2 or self.body_offsets.shape[1] != settings.D:
            raise ValueError(f"body_offsets must be (M, {settings.D}), got "
                             f"{self.body_offsets.shape}")
        self.height_delta = None if height_delta is None else np.array(height_delta, float)
        self.measurement = measurement_model(self.rn_positions, path_loss, bias,
                                             self.height_delta)
        self.engine: BatchedEngine | None = None
        self.last_t_ns: int | None = None
        self.offsets_world = np.zeros_like(self.body_offsets)
        self.counters = TrackerCounters()
        self.model: PathLossModelMsg | None = None
        """The model message `use_model` last switched to (None: the constructor's path loss)."""

    @property
    def M(self) -> int:
        return self.body_offsets.shape[0]

    @property
    def N(self) -> int:
        return self.rn_positions.shape[0]

    @property
    def started(self) -> bool:
        return self.engine is not None

    def set_path_loss(self, path_loss: PathLossModel, bias: ArrayLike | None = None) -> None:
        """Use a new model from the next update on (a calibration refit); the track continues."""
        self.measurement = measurement_model(self.rn_positions, path_loss, bias,
                                             self.height_delta)
        if self.engine is not None:
            self.engine = BatchedEngine(self.settings, self.measurement, self.engine.x,
                                        self.engine.P)

    def use_model(self, model: PathLossModelMsg, rn_names: Sequence[str],
                  nodes: Sequence[str]) -> None:
        """Fuse with `model` (its offsets for these RNs and nodes) from the next update on; a
        no-op when it is already the one in use."""
        if model is not self.model:
            self.set_path_loss(*model_for_formation(model, rn_names, nodes))
            self.model = model

    def advance(self, t_ns: int) -> bool:
        """Predict the track to t_ns; False (and nothing changes) when t_ns is in its past or
        the track has not started."""
        if self.engine is None or t_ns < self.last_t_ns:
            return False
        self.engine.predict(np.array([(t_ns - self.last_t_ns) * 1e-9]))
        self.last_t_ns = t_ns
        return True

    def step(self, epoch: Epoch) -> TrackEstimate | None:
        """Fuse one epoch; None when it is older than the last update, too far ahead of it
        (unless confirming a candidate time base), has no reading, or diverged."""
        if self.last_t_ns is not None and epoch.t_ns < self.last_t_ns:
            self.counters.dropped_old += 1
            return None
        candidate, self._candidate_t_ns = self._candidate_t_ns, None
        if (self.last_t_ns is not None
                and epoch.t_ns - self.last_t_ns > self.max_forward_step_ns
                and (candidate is None
                     or abs(epoch.t_ns - candidate) > self.max_forward_step_ns)):
            self.counters.future_timestamp += 1
            self._candidate_t_ns = epoch.t_ns
            return None
        z = np.asarray(epoch.z, dtype=np.float64).reshape(1, self.M * self.N)
        if not np.isfinite(z).any():
            self.counters.silent += 1
            return None
        self.offsets_world = geometry.world_offsets(self.body_offsets, epoch.carrier_attitude)
        offsets = self.offsets_world[None]
        restart = (self.engine is not None
                   and epoch.t_ns - self.last_t_ns > self.restart_after_ns)
        if self.engine is None or restart:
            self.counters.restarts += restart
            x0, P0 = initial_state(z, offsets, self.measurement)
            self.engine = BatchedEngine(self.settings, self.measurement, x0, P0)
            self.last_t_ns = epoch.t_ns
        else:
            self.advance(epoch.t_ns)
        with np.errstate(all="ignore"):  # a diverging update is caught just below
            report = self.engine.update(z, offsets)
        if not (np.isfinite(self.engine.x).all() and np.isfinite(self.engine.P).all()):
            self.counters.diverged += 1
            self.engine = None
            return None
        self.keep_on_floor()
        self.counters.epochs += 1
        return self.estimate(epoch, int(report.used[0]), int(report.rejected[0]),
                             float(report.nis[0]))

    def keep_on_floor(self) -> None:
        """Move the host estimate back onto the floor outline if it left it."""
        if self.outline is None:
            return
        x = self.engine.x[0]
        projected, outward = self.outline.project(x[:2])
        if outward is None:
            return
        self.counters.projected += 1
        x[:2] = projected
        v = x[self.settings.D:self.settings.D + 2]
        speed_out = float(v @ outward)
        if speed_out > 0:
            v -= speed_out * outward

    def estimate(self, epoch: Epoch, used: int, rejected: int, nis: float) -> TrackEstimate:
        D = self.settings.D
        x, P = self.engine.x[0], self.engine.P[0]
        position = x[position_slice(D)].copy()
        return TrackEstimate(self.formation, epoch.t_ns, position, x[velocity_slice(D)].copy(),
                             P.copy(), geometry.node_positions(position, self.offsets_world),
                             used, rejected, nis, epoch.attitude_stale, epoch.attitude_age_ns)

    def node_position(self, node: int) -> Array:
        """Current position of node `node` (0 = host) with the last attitude's offsets."""
        return self.engine.x[0, :self.settings.D] + self.offsets_world[node]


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
