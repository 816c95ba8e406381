"""The fuser's work without any transport: decoded RSS batches, attitude samples and models in,
Estimates out, one `FormationFusion` (EpochAssembler + FormationTracker of shared/tracking/) per
formation and one `ModelSchedule` for all.

`cofuse fuse` feeds it payloads in arrival order from its Zenoh inbox; the unit tests feed it
bytes. What it decides depends on message time only (shared/tracking/): a beacon round waits
until every IMU of its formation has reported at or after the round's time, and a model applies
to the rounds from its `valid_from_ns` on. A round whose IMU went quiet stops waiting when the
attitude clock (the newest attitude sample time from any node) is `max_attitude_age` past it.
Two wall-clock rules remain, each a bound on waiting: an incomplete round is closed after
`epoch_timeout` without a batch of its formation (a formation that fell silent), and the rounds
waiting for attitude are released after `max_attitude_age` of wall time without a newer
attitude sample (every IMU silent). These three are the only places where a live fuser can
differ from `cofuse track` on a recording of the same traffic (a message still in flight then
is missed). Everything that is dropped is counted in the service's Counters (logged once per
reason):

- `malformed`        — a payload that is not a valid message (it never reaches the filter);
- `unknown_formation`— a batch or attitude of a formation this fuser does not run;
- `late_readings`    — readings of a round already closed, or of a round stamped ahead of the
                       batches after it (dropped so that it holds back nothing);
- `dropped_late`     — a round older than the formation's last two updates (a filter only
                       moves forward in time; one older than the last alone undoes it:
                       `rolled_back`, see FormationTracker);
- `future_timestamp` — a round more than a minute after the formation's last update and not
                       confirmed by the next round (a clock outlier, see FormationTracker);
- `diverged`         — an update whose state came out non-finite: not published, the
                       formation's track restarts from its next round;
- `rounds_before_model` — a round earlier than the first model's `valid_from_ns`;
- `unknown_node`, `unknown_rn`, `bad_reading` — see EpochAssembler (a link heard twice in a
  round is averaged, `readings_combined`, not dropped);
- `silent_epochs`    — a round without a single usable reading.

and what happens: `batches`, `attitude_samples`, `epochs` (rounds assembled), `partial_epochs`
(rounds fused with a node missing), `missing_rounds` (coordinator rounds that never arrived:
beacon_seq numbers skipped, lost before the fuser, e.g. by Zenoh dropping puts towards a slow
subscriber), `estimates`, `attitude_stale` (estimates made without a fresh
attitude, in formations of two or more nodes), `models_late` (a model that arrived after a
formation had fused a round at or after its `valid_from_ns`: it applies from its arrival, and
the rounds in between used the previous model, unlike in `cofuse track`).
"""

from __future__ import annotations

import heapq
import itertools
import logging
from collections import deque
from collections.abc import Callable, Iterable, Sequence

import numpy as np
from cofuse.shared.clock import MAX_BEHIND_NS, READING_MAX_AHEAD_NS
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.messages import (
    AttitudeSample,
    Estimate,
    MessageError,
    PathLossModelMsg,
    RssBatch,
    decode,
)
from cofuse.shared.service import Counters
from cofuse.shared.site import Formation, Site
from cofuse.shared.tracking.assembler import Epoch, EpochAssembler
from cofuse.shared.tracking.attitude import AttitudeBuffer
from cofuse.shared.tracking.formation import FormationTracker, TrackEstimate, step_many
from cofuse.shared.tracking.measurement import model_for_formation
from cofuse.shared.tracking.pipeline import (
    DROPS,
    TrackingParts,
    formation_counts,
    tracking_parts,
)
from cofuse.shared.tracking.schedule import ModelSchedule
from cofuse.shared.tracking.settings import TrackingSettings

log = logging.getLogger("cofuse.fuse")



class FormationFusion:
    """One formation: its readings grouped into epochs and fused by its own track with the
    model the schedule has in force at each epoch's time."""

    def __init__(self, site: Site, formation: Formation, attitude: AttitudeBuffer,
                 parts: TrackingParts, models: ModelSchedule, epoch_timeout_s: float,
                 counters: Counters, instance: str = "") -> None:
        self.name = formation.name
        self.instance = instance
        self.nodes = tuple(formation.nodes)
        self.rn_names = tuple(rn.name for rn in site.reference_nodes)
        self.counters = counters
        self.models = models
        self.epoch_timeout_s = epoch_timeout_s
        self.assembler = EpochAssembler(formation.name, self.nodes, self.rn_names, attitude,
                                        parts.grouping)
        path_loss, bias = model_for_formation(models.first, self.rn_names, self.nodes)
        self.tracker = FormationTracker(parts.filter, site.rn_positions, formation.body_offsets,
                                        path_loss, bias,
                                        height_delta=site.height_delta(formation.name),
                                        formation=formation.name, start=parts.start,
                                        outline=FloorOutline.of(site.outline_vertices))
        self.idle_deadline: float | None = None
        """When the open round or window is closed for want of batches (monotonic s)."""
        self._last_batch = 0.0
        self._like: Estimate | None = None
        """The last Estimate made, which the next is copied from (TrackEstimate.to_message)."""
        self.epochs = 0
        """Epochs assembled (the `epochs` counter, folded in by `report`)."""
        self.attitude_stale = 0
        self._reported = dict.fromkeys(self._counts(), 0)
        self.pending: deque[Epoch] = deque()
        """Epochs released and not yet fused, oldest first."""
        self.release_key: int | None = None
        """The attitude clock past which its oldest held round stops waiting, as the Fuser's
        release queue has it (None: not queued)."""
        self.idle_key: float | None = None
        """The idle deadline as the Fuser's idle queue has it (None: not queued)."""

    # Each of these queues the epochs it releases in `pending`; the Fuser fuses the pending
    # epochs of all its formations together (step_many).

    def add(self, batch: RssBatch, now: float) -> None:
        """Take `batch`; `now` (monotonic seconds) starts the idle timer."""
        self.idle_deadline = now + self.epoch_timeout_s
        self._last_batch = now
        self.pending.extend(self.assembler.add(batch))

    def release(self, clock_ns: int | None) -> bool:
        """The rounds whose attitude has arrived or that waited long enough by the attitude
        clock `clock_ns`; whether there were any."""
        released = self.assembler.release(clock_ns)
        self.pending.extend(released)
        return bool(released)

    def close_if_idle(self, now: float) -> None:
        """Once no batch came for `epoch_timeout_s`: close an open coordinator round, however
        incomplete, and the windows whose end plus lateness the reading clock would have passed
        by now (windows wait for sparse scanners' next reports, however long the timeout)."""
        if self.idle_deadline is None or now < self.idle_deadline:
            return
        idle_ns = round((now - self._last_batch) * 1e9)
        self.pending.extend(self.assembler.close_idle(idle_ns))
        self.idle_deadline = None if not self.assembler.is_open else now + self.epoch_timeout_s

    def release_all(self) -> None:
        if self.assembler.held:
            self.pending.extend(self.assembler.release_all())

    def flush(self) -> None:
        self.idle_deadline = None
        self.pending.extend(self.assembler.flush())

    def next_epoch(self) -> Epoch | None:
        """The oldest pending epoch that a model applies to, switched to that model; None when
        nothing is pending (epochs before the first model are dropped, counted)."""
        while self.pending:
            epoch = self.pending.popleft()
            self.epochs += 1
            model = self.models.at(epoch.t_ns)
            if model is None:
                self.counters.drop("rounds_before_model", f"formation {self.name}: a round "
                                   "before the first model's valid_from_ns")
                continue
            self.tracker.use_model(model, self.rn_names, self.nodes)
            return epoch
        return None

    def message(self, estimate: TrackEstimate | None) -> Estimate | None:
        """The wire Estimate of a fused epoch."""
        if estimate is None:
            return None
        message = estimate.to_message(self.nodes, self.instance, self._like)
        self._like = message
        if len(self.nodes) == 1:
            # One node needs no attitude: its position is the host's whatever it is.
            message.attitude_stale = False
            return message
        if message.attitude_stale:
            self.attitude_stale += 1
        return message

    def _counts(self) -> dict[str, int]:
        counts = formation_counts(self.assembler, self.tracker)
        counts["epochs"], counts["attitude_stale"] = self.epochs, self.attitude_stale
        return counts

    def report(self) -> None:
        """Count what the grouping and the track did since the last report."""
        for name, total in self._counts().items():
            delta = total - self._reported[name]
            if delta:
                self._reported[name] = total
                if name in DROPS:
                    self.counters.drop(name, f"formation {self.name}: {DROPS[name]}", n=delta)
                else:
                    self.counters.add(name, delta)


class Fuser:
    """Every formation this fuser runs, sharing one attitude buffer (node names are unique), one
    model schedule and one attitude clock (the newest `t_ns` of any attitude sample). The clock
    follows attitude only: every node's samples come through one subscription, so a quiet IMU is
    told from a late one by the other IMUs' samples, whereas the RSS subscription's thread may
    run ahead of the attitude one by any amount (at a replay's full speed, by seconds of message
    time).

    `model` is the first model: with `from_start` (a model pinned by --model) in force for every
    round, else from its `in_force_from_ns`; later ones come through `add_model`.
    """

    def __init__(self, site: Site, formations: Sequence[Formation], settings: TrackingSettings,
                 model: PathLossModelMsg, counters: Counters, *, from_start: bool = False,
                 instance: str = "", clock: Callable[[], int] | None = None) -> None:
        self.site = site
        self.clock = clock
        """The receiver's clock (ns since the epoch) that input times are checked against
        (shared/clock.py); None: no check (a library caller replaying old messages)."""
        self.counters = counters
        self.instance = instance
        self.parts = tracking_parts(settings, site.dim)
        self.epoch_timeout_s = settings.epoch_timeout
        self.attitude = AttitudeBuffer(self.parts.attitude_max_age_ns)
        self.attitude_wait_s = settings.max_attitude_age
        self.models = ModelSchedule(self.parts.sigma_db)
        self.models.add(model, 0 if from_start else model.in_force_from_ns)
        self.formations: dict[str, FormationFusion] = {}
        for formation in formations:
            self.own(formation)
        self._formation_of_node = {node: f.name for f in site.formations for node in f.nodes}
        self.clock_ns: int | None = None
        """The attitude clock: the newest t_ns of the attitude samples taken so far."""
        self._clock_moved_at: float | None = None
        self._touched: set[FormationFusion] = set()
        """Formations given input since they were last fused."""
        self._unreported: set[FormationFusion] = set()
        """Formations whose counts changed since they were last folded into `counters`."""
        self._batches = self._attitude_samples = 0
        self._reported_inputs = (0, 0)
        # What time alone releases, by due time: idle deadlines (monotonic s) and attitude
        # clocks past which a held round stops waiting, each entry (due, order, formation); an
        # entry whose due differs from its formation's key is stale and skipped. A pass then
        # costs what is due, not a visit of every formation.
        self._idle: list[tuple[float, int, FormationFusion]] = []
        self._releases: list[tuple[int, int, FormationFusion]] = []
        self._order = itertools.count()
        counters.add_source(self.report)

    def own(self, formation: Formation) -> None:
        """Fuse `formation` from now on (a fresh track unless `resume` gives it one)."""
        if formation.name not in self.formations:
            self.formations[formation.name] = FormationFusion(
                self.site, formation, self.attitude, self.parts, self.models,
                self.epoch_timeout_s, self.counters, self.instance)

    def drop(self, name: str) -> None:
        """Stop fusing formation `name` (another fuser owns it now); what it held is dropped
        with it, counted in `handed_over`: its new owner continues from the last estimate."""
        dropped = self.formations.pop(name, None)
        if dropped is not None:
            dropped.report()
            self._touched.discard(dropped)
            self._unreported.discard(dropped)
            self.counters.add("handed_over")

    def resume(self, payload: object) -> bool:
        """Continue the track of the Estimate `payload` (the last one published for a
        formation this fuser runs and has not started yet); False when it does not apply."""
        try:
            estimate = decode(Estimate, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return False
        formation = self.formations.get(estimate.formation)
        if formation is None or len(estimate.position) != self.site.dim:
            return False
        x = estimate.position + estimate.velocity
        P = np.reshape(estimate.covariance, (estimate.covariance_dim,) * 2)
        resumed = formation.tracker.resume(estimate.t_ns, x, P)
        self.counters.add("resumed", resumed)
        return resumed

    def add_model(self, model: PathLossModelMsg) -> None:
        """Schedule a newer model from its `in_force_from_ns` on."""
        start = model.in_force_from_ns
        self.models.add(model, start)
        passed = [f.name for f in self.formations.values()
                  if f.tracker.last_t_ns is not None and f.tracker.last_t_ns >= start]
        if passed:
            self.counters.add("models_late")
            log.warning("a model fitted at %d, valid from %d, arrived after %s had fused rounds "
                        "from then on: it applies from now", model.fitted_at_ns, start,
                        ", ".join(passed))
        in_use = [f.tracker.last_t_ns for f in self.formations.values()
                  if f.tracker.last_t_ns is not None]
        if in_use:
            self.models.forget_before(min(in_use))

    def take(self, items: Iterable[tuple[str, bytes]], now: float) -> list[Estimate]:
        """Take a burst of ("rss" | "attitude", payload) items, then fuse every epoch they
        released, all formations together; the estimates."""
        for kind, payload in items:
            if kind == "rss":
                self._rss(payload, now)
            else:
                self._attitude(payload, now)
        return self._fuse_pending()

    def rss(self, payload: object, now: float) -> list[Estimate]:
        """Take one RssBatch payload; the estimates of the rounds it released."""
        self._rss(payload, now)
        return self._fuse_pending()

    def attitude_sample(self, payload: object, now: float) -> list[Estimate]:
        """Take one AttitudeSample payload; the estimates of the rounds it released."""
        self._attitude(payload, now)
        return self._fuse_pending()

    def _rss(self, payload: object, now: float) -> None:
        self._batches += 1
        try:
            batch = decode(RssBatch, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return
        formation = self.formations.get(batch.formation)
        if formation is None:
            self.counters.drop("unknown_formation", f"RSS batch of {batch.formation!r}")
            return
        if self.clock is not None:
            times = batch.rss_t_ns
            if not self._plausible(max(times, default=batch.t_ns),
                                   min(times, default=batch.t_ns), "RSS batch", batch.node):
                return
        formation.add(batch, now)
        self._queue_idle(formation)
        self._queue_release(formation)
        self._touched.add(formation)

    def _attitude(self, payload: object, now: float) -> None:
        self._attitude_samples += 1
        try:
            sample = decode(AttitudeSample, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return
        node, t_ns = sample.node, sample.t_ns
        formation = self.formations.get(self._formation_of_node.get(node, ""))
        if formation is None or formation.name != sample.formation:
            self.counters.drop("unknown_formation",
                               f"attitude of {node!r} in {sample.formation!r}")
            return
        if self.clock is not None and not self._plausible(t_ns, t_ns, "attitude", node):
            return
        self.attitude.add(node, t_ns, sample.roll, sample.pitch, sample.yaw)
        self._tick_clock(t_ns, now)
        # Most samples release nothing (a round waits for every node's IMU): then the oldest
        # held round, and so its place in the release queue, is what it was.
        if formation.release(self.clock_ns):
            self._queue_release(formation)
            self._touched.add(formation)

    def _plausible(self, newest_ns: int, oldest_ns: int, kind: str, node: str) -> bool:
        """Whether the times of an input are within the tolerance of the receiver's clock; an
        input that is not is dropped whole (counted) before it reaches any round or clock. Only
        with a clock."""
        now_ns = self.clock()
        if newest_ns - now_ns > READING_MAX_AHEAD_NS:
            self.counters.drop("ahead_of_clock", f"{kind} of {node!r} stamped "
                               f"{(newest_ns - now_ns) * 1e-9:.3g} s ahead of this host's clock")
            return False
        if now_ns - oldest_ns > MAX_BEHIND_NS:
            self.counters.drop("behind_clock", f"{kind} of {node!r} stamped "
                               f"{(now_ns - oldest_ns) * 1e-9:.3g} s behind this host's clock")
            return False
        return True

    def release_due(self, now: float) -> list[Estimate]:
        """What time alone releases: idle rounds closed, rounds whose attitude waited past the
        maximum age by the attitude clock, and — after `attitude_wait_s` of wall time without a
        newer attitude sample — every waiting round."""
        idle = self._idle
        while idle and idle[0][0] <= now:
            due, _, formation = heapq.heappop(idle)
            if formation.idle_key != due or self.formations.get(formation.name) is not formation:
                continue
            formation.idle_key = None
            formation.close_if_idle(now)
            self._queue_idle(formation)
            self._queue_release(formation)
            self._touched.add(formation)
        silent = (self._clock_moved_at is not None
                  and now - self._clock_moved_at >= self.attitude_wait_s)
        releases = self._releases
        while releases and (silent or (self.clock_ns is not None
                                       and releases[0][0] < self.clock_ns)):
            due, _, formation = heapq.heappop(releases)
            if (formation.release_key != due
                    or self.formations.get(formation.name) is not formation):
                continue
            formation.release_key = None
            if silent:
                formation.release_all()
            else:
                formation.release(self.clock_ns)
                self._queue_release(formation)
            self._touched.add(formation)
        return self._fuse_pending()

    def _queue_idle(self, formation: FormationFusion) -> None:
        due = formation.idle_deadline
        if due is not None and (formation.idle_key is None or due < formation.idle_key):
            formation.idle_key = due
            heapq.heappush(self._idle, (due, next(self._order), formation))

    def _queue_release(self, formation: FormationFusion) -> None:
        due = formation.assembler.release_after()
        if due is not None and due != formation.release_key:
            formation.release_key = due
            heapq.heappush(self._releases, (due, next(self._order), formation))

    def flush(self) -> list[Estimate]:
        """Every open and waiting round, fused with what has arrived (the fuser is stopping)."""
        for formation in self.formations.values():
            formation.flush()
            self._touched.add(formation)
        return self._fuse_pending()

    def _fuse_pending(self) -> list[Estimate]:
        """Fuse the pending epochs in waves — the oldest of every formation, then the next... —
        each wave in one `step_many` call."""
        estimates = []
        waiting = [f for f in self._touched if f.pending]
        while waiting:
            work = [(f, epoch) for f in waiting if (epoch := f.next_epoch()) is not None]
            results = step_many([(f.tracker, epoch) for f, epoch in work])
            for (f, _), result in zip(work, results):
                message = f.message(result)
                if message is not None:
                    estimates.append(message)
            waiting = [f for f in waiting if f.pending]
        self._unreported |= self._touched
        self._touched.clear()
        return estimates

    def report(self) -> None:
        """Fold what the formations counted since the last call into `counters` (which calls
        this before every read): the hot path counts in plain attributes, not under the
        counters' lock once per message."""
        batches, samples = self._reported_inputs
        if self._batches != batches:
            self.counters.add("batches", self._batches - batches)
        if self._attitude_samples != samples:
            self.counters.add("attitude_samples", self._attitude_samples - samples)
        self._reported_inputs = (self._batches, self._attitude_samples)
        for formation in self._unreported:
            formation.report()
        self._unreported.clear()

    def _tick_clock(self, t_ns: int, now: float) -> None:
        if self.clock_ns is None or t_ns > self.clock_ns:
            self.clock_ns = t_ns
            self._clock_moved_at = now
