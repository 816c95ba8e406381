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

import msgspec
import numpy as np
from cofuse.shared import geometry, pathloss
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterSettings,
    RobustUpdate,
    RssMeasurementModel,
    position_slice,
    velocity_slice,
)
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.messages import Estimate, PathLossModelMsg
from cofuse.shared.pathloss import D_MIN, PathLossModel
from cofuse.shared.tracking.rounds import (
    GroupingSettings,
    Round,
    RoundCounters,
    SequenceRounds,
    WindowRounds,
    choose_grouping,
)
from cofuse.shared.tracking.settings import TrackingSettings
from cofuse.shared.tracking.start import (
    DEFAULT_CONSISTENCY_PROBABILITY,
    DEFAULT_CONSISTENCY_WINDOW_NS,
    DEFAULT_START_WINDOW_NS,
    MIN_ANCHORS,
    ConsistencyMonitor,
    StartPool,
    fix,
)
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

Array = NDArray[np.float64]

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


@dataclass(frozen=True)
class Epoch:
    """One formation's readings for one update: a coordinator round or a window of readings
    (shared/tracking/rounds.py), with the attitude at its time.

    `z` (M, N) dBm, the mean of `count` (M, N) readings per link, NaN = not heard. `beacon_seq`
    is the coordinator's counter, None for a window. `attitude` (M, 3) roll/pitch/yaw in radians
    per node, row 0 being the carrier's attitude used for the geometry (see `EpochAssembler`), or
    None when the formation never had one. `attitude_stale` is True when no sample was within the
    maximum age (the last known or zero attitude was used, or none exists); `attitude_age_ns` is
    |t − t_sample| of the carrier attitude, -1 when none.
    """

    formation: str
    t_ns: int
    beacon_seq: int | None
    z: Array
    attitude: Array | None
    attitude_stale: bool
    attitude_age_ns: int
    count: NDArray[np.int64] | None = None

    @property
    def carrier_attitude(self) -> Array:
        return np.zeros(3) if self.attitude is None else self.attitude[0]

    @property
    def readings(self) -> int:
        """Readings this epoch combines."""
        if self.count is None:
            return int(np.count_nonzero(np.isfinite(self.z)))
        return int(self.count.sum())

    @property
    def anchors(self) -> int:
        """Distinct reference nodes heard by any node of the formation."""
        return int(np.count_nonzero(np.isfinite(self.z).any(axis=0)))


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
    beacon_seq: int | None
    rn: list[str]
    rss_dbm: list[float]

    def reading_times(self) -> list[int]: ...


@dataclass
class AssemblerCounters:
    """Inputs the assembler dropped or merged, by reason (readings unless said otherwise)."""

    unknown_node: int = 0
    """Batches of a node that is not in the formation."""
    unknown_rn: int = 0
    bad_reading: int = 0
    """Readings outside [-120, 0) dBm."""
    no_beacon_seq: int = 0
    """Readings without a beacon_seq under `--grouping sequence`."""
    grouping_switched: int = 0
    """Formations that saw a batch without a beacon_seq after rounds and moved to windows."""


class EpochAssembler:
    """Groups one formation's readings into Epochs with the policy of shared/tracking/rounds.py
    (rounds by `beacon_seq`, else windows of message time; `grouping` chooses, "auto" from the
    first batch: with a `beacon_seq`, rounds; without, windows — and a formation fed rounds that
    then gets a batch without one moves to windows for good, counted in `grouping_switched`).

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
                 attitude: AttitudeBuffer | None = None,
                 grouping: GroupingSettings = GroupingSettings()) -> None:
        self.formation = formation
        self.nodes = tuple(nodes)
        self.rn_names = tuple(rn_names)
        self._node_index = {name: i for i, name in enumerate(self.nodes)}
        self._rn_index = {name: j for j, name in enumerate(self.rn_names)}
        self.attitude = attitude
        self.grouping = grouping
        self.counters = AssemblerCounters()
        self.policy: SequenceRounds | WindowRounds | None = None
        self._retired = RoundCounters()
        """Counters of a sequence policy the formation moved away from."""
        self._held: deque[Round] = deque()
        """Closed rounds waiting for their attitude, oldest first."""
        self._last_carrier: Array | None = None

    @property
    def held(self) -> int:
        """Closed rounds waiting for their attitude."""
        return len(self._held)

    @property
    def round_counters(self) -> RoundCounters:
        """What the grouping did, over the assembler's life."""
        current = self.policy.counters if self.policy is not None else RoundCounters()
        return RoundCounters(**{name: getattr(current, name) + getattr(self._retired, name)
                                for name in RoundCounters.__dataclass_fields__})

    @property
    def is_open(self) -> bool:
        """Whether a round is still collecting readings."""
        return self.policy is not None and self.policy.is_open

    def add(self, batch: BeaconBatch) -> list[Epoch]:
        """Take one batch; the epochs released (rounds it closed whose attitude is known)."""
        node = self._node_index.get(batch.node)
        if node is None or batch.formation != self.formation:
            self.counters.unknown_node += 1
            return []
        rn, rss, times = self._readings(batch)
        policy = self._policy_for(batch)
        if policy is None:
            self.counters.no_beacon_seq += len(rn)
            return []
        if isinstance(policy, SequenceRounds):
            rounds = policy.add(node, int(batch.beacon_seq), rn, rss, times, int(batch.t_ns))
        else:
            rounds = policy.add(node, rn, rss, times)
        self._held.extend(rounds)
        return self.release()

    def _readings(self, batch: BeaconBatch) -> tuple[NDArray[np.int64], Array, NDArray[np.int64]]:
        """The batch's readings of known RNs within the physical range: (RN index, dBm, t_ns)."""
        index = self._rn_index
        rn = np.fromiter((index.get(name, -1) for name in batch.rn), dtype=np.int64,
                         count=len(batch.rn))
        rss = np.asarray(batch.rss_dbm, dtype=np.float64)
        t_ns = np.asarray(batch.reading_times(), dtype=np.int64)
        known = rn >= 0
        valid = known & (rss >= -120.0) & (rss < 0.0)  # NaN compares False: not valid
        if not valid.all():
            self.counters.unknown_rn += int(np.count_nonzero(~known))
            self.counters.bad_reading += int(np.count_nonzero(known & ~valid))
            rn, rss, t_ns = rn[valid], rss[valid], t_ns[valid]
        return rn, rss, t_ns

    def _policy_for(self, batch: BeaconBatch) -> SequenceRounds | WindowRounds | None:
        has_seq = batch.beacon_seq is not None
        M, N = len(self.nodes), len(self.rn_names)
        if self.policy is None:
            if self.grouping.grouping == "sequence" and not has_seq:
                return None
            if choose_grouping(self.grouping.grouping, has_seq) == "sequence":
                self.policy = SequenceRounds(M, N)
            else:
                self.policy = WindowRounds(M, N, self.grouping.window_ns,
                                           self.grouping.lateness_ns)
        elif isinstance(self.policy, SequenceRounds) and not has_seq:
            if self.grouping.grouping == "sequence":
                return None
            # Auto: readings without a round joined a formation fed rounds (say, a scanner
            # beside a coordinator); windows group both shapes, rounds only one.
            self.counters.grouping_switched += 1
            self._held.extend(self.policy.close())
            self._retired = self.round_counters
            self.policy = WindowRounds(M, N, self.grouping.window_ns, self.grouping.lateness_ns)
        return self.policy

    def release(self, clock_ns: int | None = None) -> list[Epoch]:
        """The held rounds whose attitude is now known, or — with the attitude clock `clock_ns`
        (the newest attitude sample time) past their time by more than the maximum attitude age
        — that waited long enough."""
        out = []
        while self._held and self._settled(self._held[0].t_ns, clock_ns):
            out.append(self._epoch(self._held.popleft()))
        return out

    def release_all(self) -> list[Epoch]:
        """Every held round, with whatever attitude has arrived."""
        out = [self._epoch(held) for held in self._held]
        self._held.clear()
        return out

    def close_idle(self, idle_ns: int) -> list[Epoch]:
        """What `idle_ns` without a reading closes: a coordinator round, however incomplete;
        the windows a reading `idle_ns` after the newest one would close. The epochs released."""
        if isinstance(self.policy, WindowRounds) and self.policy.clock_ns is not None:
            self._held.extend(self.policy.close_until(self.policy.clock_ns + idle_ns))
            return self.release()
        return self.close()

    def close(self) -> list[Epoch]:
        """Close the open round, if any, however incomplete; the epochs released."""
        if self.policy is not None:
            self._held.extend(self.policy.close())
        return self.release()

    def flush(self) -> list[Epoch]:
        """Close the open round and release every round (the end of a stream)."""
        if self.policy is not None:
            self._held.extend(self.policy.close())
        return self.release_all()

    def _settled(self, t_ns: int, clock_ns: int | None) -> bool:
        buffer = self.attitude
        if buffer is None:
            return True
        if clock_ns is not None and clock_ns > t_ns + buffer.max_age_ns:
            return True
        return all(buffer.has_sample_from(n, t_ns) for n in self.nodes if buffer.knows(n))

    def _epoch(self, held: Round) -> Epoch:
        attitude, stale, age = self._attitude_at(held.t_ns)
        return Epoch(self.formation, held.t_ns, held.beacon_seq, held.z, attitude, stale, age,
                     held.count)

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

    def __init__(self, sigma_db: float | None = None) -> None:
        self._entries: list[tuple[int, PathLossModelMsg]] = []
        self.sigma_db = sigma_db
        """The measurement noise of the settings, in place of each model's sigma (None: the
        model's own)."""

    def __len__(self) -> int:
        return len(self._entries)

    def add(self, model: PathLossModelMsg, from_ns: int) -> None:
        if self.sigma_db is not None:
            model = msgspec.structs.replace(model, sigma=self.sigma_db)
        self._entries.append((int(from_ns), model))

    @property
    def first(self) -> PathLossModelMsg:
        """The earliest model added (what a track is built with before any round)."""
        return self._entries[0][1]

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


@dataclass(frozen=True)
class TrackEstimate:
    """The state of one formation after fusing one epoch. `start` is why this estimate begins a
    track ("first", "silence", "diverged", "inconsistent"), "" when it continues one."""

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
    start: str = ""

    def to_message(self, nodes: Sequence[str], fuser: str = "") -> Estimate:
        """The wire Estimate the live fuser (instance `fuser`) publishes."""
        return Estimate(t_ns=self.t_ns, formation=self.formation,
                        position=self.position.tolist(), velocity=self.velocity.tolist(),
                        covariance=self.covariance.ravel().tolist(),
                        covariance_dim=self.covariance.shape[0], node=list(nodes),
                        node_position=self.node_positions.tolist(), readings_used=self.used,
                        readings_rejected=self.rejected, attitude_age_ns=self.attitude_age_ns,
                        attitude_stale=self.attitude_stale, track_start=self.start,
                        fuser=fuser)


@dataclass
class TrackerCounters:
    epochs: int = 0
    """Epochs fused (a track's start included)."""
    dropped_old: int = 0
    """Epochs older than the last update, dropped (time only moves forward in a filter)."""
    silent: int = 0
    """Epochs without a single usable reading (nothing to fuse)."""
    pooled: int = 0
    """Epochs whose readings were kept for a start's fix (too few anchors yet), not fused."""
    starts: int = 0
    """Tracks started from a fix: the first one and every restart below."""
    restarts: int = 0
    """Tracks started afresh after a silence longer than `restart_after_ns`."""
    reinitialised: int = 0
    """Tracks re-initialised because their innovations stayed inconsistent."""
    future_timestamp: int = 0
    """Epochs more than `max_forward_step_ns` after the last update, not fused (see `step`)."""
    diverged: int = 0
    """Updates whose state or covariance came out non-finite: not reported, track restarted."""
    projected: int = 0
    """Updates whose estimate left the floor outline and was moved back onto it."""
    link_updates: int = 0
    links_dropped: int = 0


@dataclass(frozen=True)
class UpdatePlan:
    """An epoch that is an ordinary EKF update of a running track: its readings (1, M·N)."""

    z: Array


@dataclass(frozen=True)
class StartSettings:
    """How a track starts and when it re-initialises (shared/tracking/start.py)."""

    window_ns: int = DEFAULT_START_WINDOW_NS
    min_anchors: int = MIN_ANCHORS
    consistency_window_ns: int = DEFAULT_CONSISTENCY_WINDOW_NS
    consistency_probability: float | None = DEFAULT_CONSISTENCY_PROBABILITY


class FormationTracker:
    """One formation's EKF track: started from a multilateration fix on at least three distinct
    anchors (shared/tracking/start.py; the readings of epochs with fewer are pooled over a short
    window), advanced by the time between epochs from their timestamps, updated by the
    BatchedEngine with the attitude's world offsets. Deterministic: the same epochs give
    bit-identical estimates.

    `height_delta` (M, N): node heights minus RN heights, for a 2D site with heights (slant
    ranges). After a silence longer than `restart_after_ns`, after a diverged update, and when the
    innovations stay inconsistent (ConsistencyMonitor), the track starts afresh from a new fix;
    the first estimate of every track says why (`TrackEstimate.start`). With an `outline`, the
    host estimate is kept on the floor (FloorOutline). The engine is a one-formation
    BatchedEngine (K = 1): formations report at their own times and with their own per-node
    offsets, which one shared measurement model cannot hold.

    Two guards keep one bad input from ending a track. An epoch more than `max_forward_step_ns`
    after the last update is not fused but held as a candidate time base: if the next epoch is
    within that bound of it, the clock really moved (a long outage) and that epoch is fused,
    restarting the track; otherwise the candidate was an outlier. Either way the candidate is
    counted in `future_timestamp`. An update whose state or covariance is not finite is counted
    in `diverged`, not reported, and the next epochs start a fresh track.
    """

    def __init__(self, settings: FilterSettings, rn_positions: ArrayLike, body_offsets: ArrayLike,
                 path_loss: PathLossModel, bias: ArrayLike | None = None, *,
                 height_delta: ArrayLike | None = None, formation: str = "",
                 restart_after_ns: int = DEFAULT_RESTART_AFTER_NS,
                 max_forward_step_ns: int = MAX_FORWARD_STEP_NS,
                 outline: FloorOutline | None = None,
                 start: StartSettings = StartSettings()) -> None:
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
        self.pool = StartPool(start.window_ns, start.min_anchors)
        self.consistency = ConsistencyMonitor(start.consistency_window_ns,
                                              start.consistency_probability)
        self._start_reason = "first"
        """Why the next track starts (while `engine` is None)."""
        self._resumed = False
        """The next estimate continues a resumed track (flagged "resumed")."""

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

    def resume(self, t_ns: int, x: ArrayLike, P: ArrayLike) -> bool:
        """Continue the track that an estimate published at t_ns describes (state x (S,) =
        [position, velocity], covariance P (S, S)): a formation taken over from another fuser,
        or this fuser's own before a restart. Its next estimate is flagged "resumed"; a silence
        longer than the restart gap still starts afresh. False (nothing changes) when the track
        has started already or the state does not fit."""
        x = np.asarray(x, dtype=np.float64)
        P = np.asarray(P, dtype=np.float64)
        S = self.settings.S
        if (self.engine is not None or x.shape != (S,) or P.shape != (S, S)
                or not (np.isfinite(x).all() and np.isfinite(P).all())):
            return False
        self.engine = BatchedEngine(self.settings, self.measurement, x[None].copy(),
                                    P[None].copy())
        self.last_t_ns = int(t_ns)
        self._resumed = True
        self.consistency.reset()
        return True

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
        (unless confirming a candidate time base), has no reading, is pooled for a start's fix,
        or diverged. `step_many` does the same for many trackers at once."""
        plan = self.prepare(epoch)
        if not isinstance(plan, UpdatePlan):
            return plan
        self.advance(epoch.t_ns)
        with np.errstate(all="ignore"):  # a diverging update is caught in finish()
            report = self.engine.update(plan.z, self.offsets_world[None])
        return self.finish(epoch, int(report.used[0]), int(report.rejected[0]),
                           float(report.nis[0]))

    def prepare(self, epoch: Epoch) -> UpdatePlan | TrackEstimate | None:
        """Everything of `step` before the EKF update: the guards, and a track's (re)start. An
        UpdatePlan when the epoch is an ordinary update of a running track, else what `step`
        returns for it."""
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
        if self.engine is not None and epoch.t_ns - self.last_t_ns > self.restart_after_ns:
            self.counters.restarts += 1
            self._stop_track("silence")
        if self.engine is None:
            return self._start(epoch)
        return UpdatePlan(z)

    def finish(self, epoch: Epoch, used: int, rejected: int, nis: float
               ) -> TrackEstimate | None:
        """Everything of `step` after the EKF update of an UpdatePlan."""
        if not (np.isfinite(self.engine.x).all() and np.isfinite(self.engine.P).all()):
            self.counters.diverged += 1
            self._stop_track("diverged")
            return None
        if self.consistency.add(epoch.t_ns, nis, used):
            self.counters.reinitialised += 1
            self._stop_track("inconsistent")
            return self._start(epoch)
        self.keep_on_floor()
        self.counters.epochs += 1
        start, self._resumed = ("resumed" if self._resumed else ""), False
        return self.estimate(epoch, used, rejected, nis, start=start)

    def _stop_track(self, reason: str) -> None:
        self.engine = None
        self._resumed = False
        self._start_reason = reason
        self.pool.clear()
        self.consistency.reset()

    def _start(self, epoch: Epoch) -> TrackEstimate | None:
        """Pool the epoch's readings; once they hold enough anchors, start the track at their
        fix (the estimate of this epoch, flagged with why the track starts)."""
        self.pool.add(epoch.t_ns, epoch.z, epoch.count)
        if not self.pool.ready:
            self.counters.pooled += 1
            return None
        x0, P0 = fix(self.pool.pooled(), self.offsets_world, self.measurement, self.outline)
        if not (np.isfinite(x0).all() and np.isfinite(P0).all()):
            self.counters.pooled += 1
            return None
        self.engine = BatchedEngine(self.settings, self.measurement, x0[None], P0[None])
        self.last_t_ns = epoch.t_ns
        readings = self.pool.readings
        self.pool.clear()
        self.counters.starts += 1
        self.counters.epochs += 1
        reason, self._start_reason = self._start_reason, ""
        return self.estimate(epoch, readings, 0, float("nan"), start=reason)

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

    def estimate(self, epoch: Epoch, used: int, rejected: int, nis: float, start: str = ""
                 ) -> TrackEstimate:
        D = self.settings.D
        x, P = self.engine.x[0], self.engine.P[0]
        position = x[position_slice(D)].copy()
        return TrackEstimate(self.formation, epoch.t_ns, position, x[velocity_slice(D)].copy(),
                             P.copy(), geometry.node_positions(position, self.offsets_world),
                             used, rejected, nis, epoch.attitude_stale, epoch.attitude_age_ns,
                             start)

    def node_position(self, node: int) -> Array:
        """Current position of node `node` (0 = host) with the last attitude's offsets."""
        return self.engine.x[0, :self.settings.D] + self.offsets_world[node]


def step_many(work: Sequence[tuple[FormationTracker, Epoch]]) -> list[TrackEstimate | None]:
    """`tracker.step(epoch)` for each (tracker, epoch) pair — each tracker at most once — with
    the EKF predict and update of every ordinary update done in one BatchedEngine call per
    stack of alike formations: the same filter settings, model in force and shape (M, N, slant
    ranges or not). Formations are stacked with their own state, covariance, time step, attitude
    offsets, per-node model offsets and heights, so the estimates are those of `step`, bit for
    bit (tests/unit/test_tracker.py), at a fraction of the cost per formation."""
    out: list[TrackEstimate | None] = [None] * len(work)
    stacks: dict[tuple, list[int]] = {}
    plans: dict[int, UpdatePlan] = {}
    for k, (tracker, epoch) in enumerate(work):
        plan = tracker.prepare(epoch)
        if isinstance(plan, UpdatePlan) and not (np.isfinite(tracker.engine.x).all()
                                                 and np.isfinite(tracker.engine.P).all()):
            out[k] = tracker.finish(epoch, 0, 0, float("nan"))  # counted as diverged
        elif isinstance(plan, UpdatePlan):
            plans[k] = plan
            m = tracker.measurement
            key = (id(tracker.settings), id(tracker.model) if tracker.model is not None
                   else id(m.path_loss), tracker.M, tracker.N, type(m), m.bias is None)
            stacks.setdefault(key, []).append(k)
        else:
            out[k] = plan
    for members in stacks.values():
        trackers = [work[k][0] for k in members]
        epochs = [work[k][1] for k in members]
        first = trackers[0]
        m = first.measurement
        T = np.array([(e.t_ns - t.last_t_ns) * 1e-9 for t, e in zip(trackers, epochs)])
        x = np.concatenate([t.engine.x for t in trackers])
        P = np.concatenate([t.engine.P for t in trackers])
        bias = None if m.bias is None else np.stack([t.measurement.bias for t in trackers])
        heights = getattr(m, "height_delta", None)
        if heights is not None:
            heights = np.stack([t.measurement.height_delta for t in trackers])
        stacked = measurement_model(first.rn_positions, m.path_loss, bias, heights)
        engine = BatchedEngine(first.settings, stacked, x, P)
        engine.predict(T)
        z = np.concatenate([plans[k].z for k in members])
        offsets = np.stack([t.offsets_world for t in trackers])
        with np.errstate(all="ignore"):  # a diverging update is caught in finish()
            report = engine.update(z, offsets)
        for i, (k, tracker, epoch) in enumerate(zip(members, trackers, epochs)):
            tracker.engine.x[0] = engine.x[i]
            tracker.engine.P[0] = engine.P[i]
            tracker.last_t_ns = epoch.t_ns
            out[k] = tracker.finish(epoch, int(report.used[i]), int(report.rejected[i]),
                                    float(report.nis[i]))
    return out


@dataclass(frozen=True)
class TrackingParts:
    """A TrackingSettings file as the pieces the tracking code takes."""

    filter: FilterSettings
    grouping: GroupingSettings
    start: StartSettings
    attitude_max_age_ns: int
    sigma_db: float | None


def tracking_parts(settings: TrackingSettings, dim: int) -> TrackingParts:
    """What `cofuse fuse` and `cofuse track` both build from one settings file."""
    robust = RobustUpdate(kind=settings.robust, huber_k=settings.huber_k,
                          gate_probability=settings.gate_probability)
    return TrackingParts(
        FilterSettings(D=dim, q=settings.q, robust=robust),
        GroupingSettings(settings.grouping, settings.window_ns, settings.lateness_ns),
        StartSettings(window_ns=settings.start_window_ns,
                      consistency_probability=settings.reinit_probability),
        settings.max_attitude_age_ns, settings.sigma_db)


DROPS: dict[str, str] = {
    "unknown_node": "batches of a node that is not in the formation",
    "unknown_rn": "readings of a reference node the site does not have",
    "bad_reading": "readings outside [-120, 0) dBm",
    "no_beacon_seq": "readings without a beacon_seq under grouping `sequence`",
    "late_readings": "readings of a round or window already closed",
    "dropped_late": "epochs older than the track's last update",
    "future_timestamp": "epochs far ahead of the track's time that the next epoch did not confirm",
    "diverged": "updates whose state came out non-finite (the track restarts)",
    "silent_epochs": "epochs without a single usable reading",
}
"""Why an input of a formation was not fused, by counter name (shared by `cofuse fuse` and
`cofuse track`, so both report the same reasons)."""


def formation_counts(assembler: EpochAssembler, tracker: FormationTracker) -> dict[str, int]:
    """The counters of one formation's grouping and track, under the names both programs
    report: the DROPS, and what happened to the rest."""
    a, r, t = assembler.counters, assembler.round_counters, tracker.counters
    return {"readings": r.readings, "readings_combined": r.combined,
            "partial_epochs": r.partial_rounds, "sequence_restarts": r.sequence_restarts,
            "grouping_switched": a.grouping_switched, "pooled_epochs": t.pooled,
            "track_starts": t.starts, "restarts": t.restarts, "reinitialised": t.reinitialised,
            "unknown_node": a.unknown_node, "unknown_rn": a.unknown_rn,
            "bad_reading": a.bad_reading, "no_beacon_seq": a.no_beacon_seq,
            "late_readings": r.late, "dropped_late": t.dropped_old,
            "future_timestamp": t.future_timestamp, "diverged": t.diverged,
            "silent_epochs": t.silent}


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
