"""One formation's EKF track (FormationTracker), and many formations advanced in one stacked
update (step_many)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import msgspec
import numpy as np
from cofuse.shared import geometry
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterSettings,
    position_slice,
    velocity_slice,
)
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.messages import Estimate, PathLossModelMsg
from cofuse.shared.pathloss import PathLossModel
from cofuse.shared.tracking.assembler import (
    Epoch,
)
from cofuse.shared.tracking.measurement import (
    measurement_model,
    model_for_formation,
)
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

Array = NDArray[np.float64]


DEFAULT_RESTART_AFTER_NS = 5_000_000_000
"""A formation silent for longer than 5 s starts a new track: in that time a walker may have
gone 3-5 m anywhere, so its old velocity only misleads, and a constant-velocity prediction over
minutes leaves a covariance so large that the first update is numerically meaningless."""

MAX_FORWARD_STEP_NS = 60_000_000_000
"""A round more than 60 s after the formation's last update is a clock outlier (a gateway stamping
one frame far in the future) until the next round confirms the new time base: fusing it would
move the track's time there and drop every genuine round after it as older. Longer than any
restart gap worth bridging, far shorter than a clock error that would freeze a track."""

class TrackEstimate(msgspec.Struct, frozen=True, gc=False):
    """The state of one formation after fusing one epoch. `start` is why this estimate begins a
    track ("first", "silence", "diverged", "inconsistent"), "" when it continues one.

    A msgspec Struct rather than a frozen dataclass, whose __init__ sets each field through
    object.__setattr__: msgspec's takes a tenth of the time, and the live fuser makes one per
    update. Not tracked by the garbage collector: its fields cannot form a cycle."""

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
    lists: tuple[list[float], list[float], list[float], list[list[float]]] | None = None
    """position, velocity, covariance (row-major) and node_positions as Python lists, when
    whoever made the estimate had them (`step_many`: one tolist per stack, not four per
    formation); `to_message` hands them to the message."""

    def to_message(self, nodes: Sequence[str], fuser: str = "", like: Estimate | None = None
                   ) -> Estimate:
        """The wire Estimate the live fuser (instance `fuser`) publishes.

        With `like`, an Estimate this method made earlier for the same formation, nodes and
        fuser, the message is a copy of it with this estimate's values, not checked again:
        `like` was checked with the same shapes and names, and every value is valid by
        construction (FormationTracker.finish never reports a non-finite state, the offsets
        come from checked attitude, times from checked readings). Checking 30 numbers again
        costs more than the rest of building the message."""
        lists = self.lists
        if lists is None:
            lists = (self.position.tolist(), self.velocity.tolist(),
                     self.covariance.ravel().tolist(), self.node_positions.tolist())
        position, velocity, covariance, node_position = lists
        if like is None:
            return Estimate(t_ns=self.t_ns, formation=self.formation, position=position,
                            velocity=velocity, covariance=covariance,
                            covariance_dim=self.covariance.shape[0], node=list(nodes),
                            node_position=node_position, readings_used=self.used,
                            readings_rejected=self.rejected,
                            attitude_age_ns=self.attitude_age_ns,
                            attitude_stale=self.attitude_stale, track_start=self.start,
                            fuser=fuser)
        # msgspec's copy runs no __post_init__; plain assignments, a dict of fields and a loop
        # of setattr cost as much again.
        message = like.__copy__()
        message.t_ns = self.t_ns
        message.position = position
        message.velocity = velocity
        message.covariance = covariance
        message.node_position = node_position
        message.readings_used = self.used
        message.readings_rejected = self.rejected
        message.attitude_age_ns = self.attitude_age_ns
        message.attitude_stale = self.attitude_stale
        message.track_start = self.start
        return message

Before = tuple[int | None, Array | None, Array | None, int]
"""A track as it was before an update: (time, stacked states (K, S), covariances (K, S, S),
this track's row) — states None: there was no track. Arrays nothing writes to again: a copy, the
stack `step_many` built (the engine copies it), or the engine a restart dropped."""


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
    rolled_back: int = 0
    """Updates undone because the next epoch was older than them but not older than the update
    before (see FormationTracker: a round stamped ahead of the stream)."""
    diverged: int = 0
    """Updates whose state or covariance came out non-finite: not reported, track restarted."""
    projected: int = 0
    """Updates whose estimate left the floor outline and was moved back onto it."""
    link_updates: int = 0
    links_dropped: int = 0

class UpdatePlan:
    """`prepare`'s answer for an epoch that is an ordinary EKF update of a running track: the
    caller runs the update with the epoch's readings. One instance, UPDATE: nothing to carry."""


UPDATE = UpdatePlan()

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

    Three guards keep one bad input from ending a track. An epoch more than
    `max_forward_step_ns` after the last update is not fused but held as a candidate time base:
    if the next epoch is within that bound of it, the clock really moved (a long outage) and that
    epoch is fused, restarting the track; otherwise the candidate was an outlier. Either way the
    candidate is counted in `future_timestamp`. An update whose state or covariance is not finite
    is counted in `diverged`, not reported, and the next epochs start a fresh track.

    And one epoch stamped ahead of the stream within that bound (a forged or mis-stamped round,
    up to the fuser's clock tolerance live, any time offline) would move the track's time there,
    and every genuine epoch after it would be older, dropped until real time caught up. So the
    track keeps what it was before its last update (time, state and covariance: the stacked
    arrays `step_many` already built, a copy of two small arrays in `step`); an epoch older than
    the last update but not older than the one before says that the last update contradicts the
    stream: it is undone (`rolled_back`), and the epoch is fused in its place, its estimate
    flagged "rolled_back" since consumers saw the undone one. Only one update can be undone, so
    one message costs at most the genuine epoch it displaced; a genuine epoch arriving late
    undoes a genuine update instead (one estimate replaced by an older one, not a stop). The
    undo also takes back a restart that the forged epoch caused (a silence longer than
    `restart_after_ns` before it, offline), a model switch in between does not matter (the
    state is the engine's, the model the schedule's), and it is a function of the epochs alone:
    the same live and offline.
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
        self.stack_key = self._stack_key()
        self.pool = StartPool(start.window_ns, start.min_anchors)
        self.consistency = ConsistencyMonitor(start.consistency_window_ns,
                                              start.consistency_probability)
        self._start_reason = "first"
        """Why the next track starts (while `engine` is None)."""
        self._resumed = False
        """The next estimate continues a resumed track (flagged "resumed")."""
        self._before: Before | None = None
        """The track before its last update, to undo that update; None once undone."""
        self._undone = False
        """The next estimate follows an undone update (flagged "rolled_back")."""

    @property
    def M(self) -> int:
        return self.body_offsets.shape[0]

    @property
    def N(self) -> int:
        return self.rn_positions.shape[0]

    @property
    def started(self) -> bool:
        return self.engine is not None

    def _stack_key(self) -> tuple:
        """Trackers with equal keys are stacked in one engine by `step_many`: the same filter
        settings, model in force and shape (M, N, slant ranges or not). Kept up to date by
        `set_path_loss` and `use_model` rather than built for every epoch."""
        m = self.measurement
        return (id(self.settings), id(self.model) if self.model is not None
                else id(m.path_loss), self.M, self.N, type(m), m.bias is None)

    def set_path_loss(self, path_loss: PathLossModel, bias: ArrayLike | None = None) -> None:
        """Use a new model from the next update on (a calibration refit); the track continues."""
        self.measurement = measurement_model(self.rn_positions, path_loss, bias,
                                             self.height_delta)
        self.stack_key = self._stack_key()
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
            self.stack_key = self._stack_key()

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
        self._before = None  # nothing of this fuser's to go back to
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
        if plan is not UPDATE:
            return plan
        self._before = (self.last_t_ns, self.engine.x.copy(), self.engine.P.copy(), 0)
        self.advance(epoch.t_ns)
        z = np.asarray(epoch.z, dtype=np.float64).reshape(1, self.M * self.N)
        with np.errstate(all="ignore"):  # a diverging update is caught in finish()
            report = self.engine.update(z, self.offsets_world[None])
        return self.finish(epoch, int(report.used[0]), int(report.rejected[0]),
                           float(report.nis[0]))

    def prepare(self, epoch: Epoch, offsets_world: Array | None = None,
                heard: bool | None = None) -> UpdatePlan | TrackEstimate | None:
        """Everything of `step` before the EKF update: the guards, and a track's (re)start.
        UPDATE when the epoch is an ordinary update of a running track, else what `step`
        returns for it. `offsets_world` and `heard` (whether any reading of the epoch is
        finite): when the caller computed them (`step_many`, for many formations at once)."""
        if self.last_t_ns is not None and epoch.t_ns < self.last_t_ns:
            before = self._before
            if before is None or (before[0] is not None and epoch.t_ns < before[0]):
                self.counters.dropped_old += 1
                return None
            self._undo(before)
        candidate, self._candidate_t_ns = self._candidate_t_ns, None
        if (self.last_t_ns is not None
                and epoch.t_ns - self.last_t_ns > self.max_forward_step_ns
                and (candidate is None
                     or abs(epoch.t_ns - candidate) > self.max_forward_step_ns)):
            self.counters.future_timestamp += 1
            self._candidate_t_ns = epoch.t_ns
            return None
        if heard is None:
            heard = bool(np.isfinite(epoch.z).any())
        if not heard:
            self.counters.silent += 1
            return None
        if offsets_world is None:
            offsets_world = geometry.world_offsets_many(self.body_offsets[None],
                                                        epoch.carrier_attitude[None])[0]
        self.offsets_world = offsets_world
        before: Before = (self.last_t_ns, None, None, 0)
        if self.engine is not None and epoch.t_ns - self.last_t_ns > self.restart_after_ns:
            self.counters.restarts += 1
            before = (self.last_t_ns, self.engine.x, self.engine.P, 0)  # its engine goes
            self._stop_track("silence")
        if self.engine is None:
            estimate = self._start(epoch)
            if self.engine is not None:
                self._before = before
            return estimate
        return UPDATE

    def _undo(self, before: Before) -> None:
        """Put the track back as it was before its last update (see the class)."""
        t_ns, xs, Ps, i = before
        self._before = None
        self.counters.rolled_back += 1
        self.last_t_ns = t_ns
        self.pool.clear()
        self.consistency.reset()
        self._undone = True
        if xs is None:
            self.engine = None
            self._start_reason = "rolled_back"
        elif self.engine is None:
            self.engine = BatchedEngine(self.settings, self.measurement, xs[i:i + 1],
                                        Ps[i:i + 1])
        else:
            self.engine.x[0] = xs[i]
            self.engine.P[0] = Ps[i]

    def finish(self, epoch: Epoch, used: int, rejected: int, nis: float,
               finite: bool | None = None) -> TrackEstimate | None:
        """Everything of `step` after the EKF update of an UpdatePlan; `finite`: whether the
        updated state and covariance are finite, when the caller checked."""
        if finite is None:
            finite = bool(np.isfinite(self.engine.x).all() and np.isfinite(self.engine.P).all())
        outcome = self._conclude(epoch, used, nis, finite)
        if not isinstance(outcome, str):
            return outcome
        return self.estimate(epoch, used, rejected, nis, start=outcome)

    def _conclude(self, epoch: Epoch, used: int, nis: float, finite: bool
                  ) -> str | TrackEstimate | None:
        """`finish` but for making the estimate of an update that stands: then the estimate's
        `start` flag; else what `finish` returns (None when diverged, a restart's estimate).
        `step_many` makes the estimates of a whole stack at once."""
        if not finite:
            self.counters.diverged += 1
            self._stop_track("diverged")
            return None
        if self.consistency.add(epoch.t_ns, nis, used):
            self.counters.reinitialised += 1
            self._stop_track("inconsistent")
            return self._start(epoch)
        self.keep_on_floor()
        self.counters.epochs += 1
        start = "rolled_back" if self._undone else "resumed" if self._resumed else ""
        self._resumed = self._undone = False
        return start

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
        self._undone = False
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
        x = self.engine.x[0].copy()
        position = x[position_slice(D)]
        return TrackEstimate(self.formation, epoch.t_ns, position, x[velocity_slice(D)],
                             self.engine.P[0].copy(),
                             geometry.node_positions(position, self.offsets_world),
                             used, rejected, nis, epoch.attitude_stale, epoch.attitude_age_ns,
                             start)

    def node_position(self, node: int) -> Array:
        """Current position of node `node` (0 = host) with the last attitude's offsets."""
        return self.engine.x[0, :self.settings.D] + self.offsets_world[node]

def step_many(work: Sequence[tuple[FormationTracker, Epoch]]) -> list[TrackEstimate | None]:
    """`tracker.step(epoch)` for each (tracker, epoch) pair — each tracker at most once — with
    the EKF predict and update of every ordinary update done in one BatchedEngine call per
    stack of alike formations (`FormationTracker.stack_key`). Formations are stacked with their
    own state, covariance, time step, attitude offsets, per-node model offsets and heights, so
    the estimates are those of `step`, bit for bit (tests/unit/test_tracker.py), at a fraction
    of the cost per formation: whatever numpy does per formation costs more than the filter
    maths of a stack, so the attitude offsets, the readings' finiteness, the state checks and
    the estimates' arrays are computed for a whole stack too."""
    out: list[TrackEstimate | None] = [None] * len(work)
    stacks: dict[tuple, list[int]] = {}
    for k, (tracker, _) in enumerate(work):
        stacks.setdefault(tracker.stack_key, []).append(k)
    for members in stacks.values():
        _step_stack(work, members, out)
    return out


def _step_stack(work: Sequence[tuple[FormationTracker, Epoch]], members: list[int],
                out: list[TrackEstimate | None]) -> None:
    """`step_many` for the pairs `members` of `work`, of one stack; their results into `out`."""
    trackers = [work[k][0] for k in members]
    epochs = [work[k][1] for k in members]
    first = trackers[0]
    # np.array of a list of equal arrays stacks them in C, np.stack in Python per array.
    offsets = geometry.world_offsets_many(np.array([t.body_offsets for t in trackers]),
                                          np.array([e.carrier_attitude for e in epochs]))
    z = np.array([e.z for e in epochs], dtype=np.float64).reshape(len(members),
                                                                    first.M * first.N)
    heard = np.isfinite(z).any(axis=1).tolist()
    rows = []
    for i, (k, tracker, epoch) in enumerate(zip(members, trackers, epochs)):
        plan = tracker.prepare(epoch, offsets[i], heard[i])
        if plan is UPDATE:
            rows.append(i)
        else:
            out[k] = plan
    if not rows:
        return
    if len(rows) < len(members):
        members = [members[i] for i in rows]
        trackers = [trackers[i] for i in rows]
        epochs = [epochs[i] for i in rows]
        z, offsets = z[rows], offsets[rows]
    x = np.concatenate([t.engine.x for t in trackers])
    P = np.concatenate([t.engine.P for t in trackers])
    if not (np.isfinite(x).all() and np.isfinite(P).all()):
        # A state gone bad before the update (a link update can do that): counted as diverged.
        finite = np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
        for i in np.flatnonzero(~finite).tolist():
            out[members[i]] = trackers[i].finish(epochs[i], 0, 0, float("nan"), finite=False)
        keep = np.flatnonzero(finite).tolist()
        if not keep:
            return
        members = [members[i] for i in keep]
        trackers = [trackers[i] for i in keep]
        epochs = [epochs[i] for i in keep]
        x, P, z, offsets = x[keep], P[keep], z[keep], offsets[keep]
    T = np.array([(e.t_ns - t.last_t_ns) * 1e-9 for t, e in zip(trackers, epochs)])
    measurement = first.measurement.stacked([t.measurement for t in trackers])
    engine = BatchedEngine(first.settings, measurement, x, P)  # copies x, P: kept for undo
    engine.predict(T)
    with np.errstate(all="ignore"):  # a diverging update is caught below
        report = engine.update(z, offsets)
    xs, Ps = engine.x, engine.P
    if np.isfinite(xs).all() and np.isfinite(Ps).all():
        finite = [True] * len(members)
    else:
        finite = (np.isfinite(xs).all(axis=1) & np.isfinite(Ps).all(axis=(1, 2))).tolist()
    used, rejected, nis = report.used.tolist(), report.rejected.tolist(), report.nis.tolist()
    stand = []
    for i, (k, tracker, epoch) in enumerate(zip(members, trackers, epochs)):
        tracker._before = (tracker.last_t_ns, x, P, i)
        # The track's state is its row of the stack from now on: nothing else writes to it.
        tracker.engine.x, tracker.engine.P = xs[i:i + 1], Ps[i:i + 1]
        tracker.last_t_ns = epoch.t_ns
        outcome = tracker._conclude(epoch, used[i], nis[i], finite[i])
        if isinstance(outcome, str):
            stand.append((i, outcome))
        else:
            out[k] = outcome
    if not stand:
        return
    # The estimates' arrays: copies of the stack (the tracks' rows change with their next
    # updates), taken after the floor projection, each estimate its views of them.
    D = first.settings.D
    states, covariances = xs.copy(), Ps.copy()
    nodes = geometry.node_positions(states[:, position_slice(D)], offsets)
    state_lists = states.tolist()
    covariance_lists = covariances.reshape(len(members), -1).tolist()
    node_lists = nodes.tolist()
    for i, start in stand:
        tracker, epoch, state, state_list = trackers[i], epochs[i], states[i], state_lists[i]
        out[members[i]] = TrackEstimate(
            tracker.formation, epoch.t_ns, state[position_slice(D)], state[velocity_slice(D)],
            covariances[i], nodes[i], used[i], rejected[i], nis[i], epoch.attitude_stale,
            epoch.attitude_age_ns, start,
            (state_list[:D], state_list[D:], covariance_lists[i], node_lists[i]))
