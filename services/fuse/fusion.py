"""The fuser's work without any transport: decoded RSS batches, attitude samples and models in,
Estimates out, one `FormationFusion` (EpochAssembler + FormationTracker of shared/tracker.py) per
formation and one `ModelSchedule` for all.

`cofuse fuse` feeds it payloads in arrival order from its Zenoh inbox; the unit tests feed it
bytes. What it decides depends on message time only (shared/tracker.py): a beacon round waits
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
- `dropped_late`     — a batch of a beacon round already closed, or a round older than the
                       formation's last update (a filter only moves forward in time);
- `future_timestamp` — a round more than a minute after the formation's last update and not
                       confirmed by the next round (a clock outlier, see FormationTracker);
- `diverged`         — an update whose state came out non-finite: not published, the
                       formation's track restarts from its next round;
- `rounds_before_model` — a round earlier than the first model's `valid_from_ns`;
- `duplicate_batch`, `unknown_node`, `unknown_rn`, `bad_reading` — see EpochAssembler;
- `silent_epochs`    — a round without a single usable reading.

and what happens: `batches`, `attitude_samples`, `epochs` (rounds assembled), `partial_epochs`
(rounds fused with a node missing), `estimates`, `attitude_stale` (estimates made without a fresh
attitude, in formations of two or more nodes), `models_late` (a model that arrived after a
formation had fused a round at or after its `valid_from_ns`: it applies from its arrival, and
the rounds in between used the previous model, unlike in `cofuse track`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import msgspec

from cofuse.services.fuse.settings import FuseSettings
from cofuse.shared.ekf import FilterSettings, RobustUpdate
from cofuse.shared.messages import AttitudeSample, Estimate, MessageError, PathLossModelMsg, RssBatch, decode
from cofuse.shared.service import Counters
from cofuse.shared.site import Formation, Site
from cofuse.shared.tracker import (
    AttitudeBuffer,
    Epoch,
    EpochAssembler,
    FormationTracker,
    ModelSchedule,
    model_for_formation,
)

log = logging.getLogger("cofuse.fuse")


def filter_settings(site: Site, settings: FuseSettings) -> FilterSettings:
    robust = RobustUpdate(kind=settings.robust, huber_k=settings.huber_k,
                          gate_probability=settings.gate_probability)
    return FilterSettings(D=site.dim, q=settings.q, robust=robust)


class FormationFusion:
    """One formation: its beacon rounds assembled into epochs and fused by its own track with
    the model the schedule has in force at each round's time."""

    # Counters of the assembler and tracker that this class reports as drops (logged once).
    _DROPS = ("dropped_late", "future_timestamp", "diverged", "duplicate_batch", "unknown_node",
              "unknown_rn", "bad_reading", "silent_epochs")

    def __init__(self, site: Site, formation: Formation, attitude: AttitudeBuffer,
                 settings: FilterSettings, models: ModelSchedule, first_model: PathLossModelMsg,
                 epoch_timeout_s: float, counters: Counters) -> None:
        self.name = formation.name
        self.nodes = tuple(formation.nodes)
        self.rn_names = tuple(rn.name for rn in site.reference_nodes)
        self.counters = counters
        self.models = models
        self.epoch_timeout_s = epoch_timeout_s
        self.assembler = EpochAssembler(formation.name, self.nodes, self.rn_names, attitude)
        path_loss, bias = model_for_formation(first_model, self.rn_names, self.nodes)
        self.tracker = FormationTracker(settings, [rn.position for rn in site.reference_nodes],
                                        formation.body_offsets, path_loss, bias,
                                        formation=formation.name)
        self._idle_deadline: float | None = None
        self._reported = dict.fromkeys(self._DROPS + ("partial_epochs",), 0)

    def add(self, batch: RssBatch, now: float) -> list[Estimate]:
        """Fuse the rounds `batch` releases; `now` (monotonic seconds) starts the idle timer."""
        self._idle_deadline = now + self.epoch_timeout_s
        return self._fuse(self.assembler.add(batch))

    def release(self, clock_ns: int | None) -> list[Estimate]:
        """Fuse the rounds whose attitude has arrived or that waited long enough by the
        attitude clock `clock_ns`."""
        return self._fuse(self.assembler.release(clock_ns)) if self.assembler.held else []

    def close_if_idle(self, now: float) -> list[Estimate]:
        """Close the open round, however incomplete, once no batch came for `epoch_timeout_s`."""
        if self._idle_deadline is None or now < self._idle_deadline:
            return []
        self._idle_deadline = None
        return self._fuse(self.assembler.close())

    def release_all(self) -> list[Estimate]:
        return self._fuse(self.assembler.release_all()) if self.assembler.held else []

    def flush(self) -> list[Estimate]:
        self._idle_deadline = None
        return self._fuse(self.assembler.flush())

    def _fuse(self, epochs: Iterable[Epoch]) -> list[Estimate]:
        estimates = []
        for epoch in epochs:
            self.counters.add("epochs")
            model = self.models.at(epoch.t_ns)
            if model is None:
                self.counters.drop("rounds_before_model", f"formation {self.name}: a round "
                                   "before the first model's valid_from_ns")
                continue
            self.tracker.use_model(model, self.rn_names, self.nodes)
            estimate = self.tracker.step(epoch)
            if estimate is not None:
                message = estimate.to_message(self.nodes)
                if len(self.nodes) == 1:
                    # One node needs no attitude: its position is the host's whatever it is.
                    message = msgspec.structs.replace(message, attitude_stale=False)
                elif message.attitude_stale:
                    self.counters.add("attitude_stale")
                estimates.append(message)
        self._report()
        return estimates

    def _report(self) -> None:
        a, t = self.assembler.counters, self.tracker.counters
        totals = {"dropped_late": a.late_batch + t.dropped_old,
                  "future_timestamp": t.future_timestamp, "diverged": t.diverged,
                  "duplicate_batch": a.duplicate_batch,
                  "unknown_node": a.unknown_node, "unknown_rn": a.unknown_rn,
                  "bad_reading": a.bad_reading, "silent_epochs": t.silent,
                  "partial_epochs": a.partial_epochs}
        for name, total in totals.items():
            delta = total - self._reported[name]
            if delta:
                self._reported[name] = total
                if name in self._DROPS:
                    self.counters.drop(name, f"formation {self.name}", n=delta)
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

    def __init__(self, site: Site, formations: Sequence[Formation], settings: FuseSettings,
                 model: PathLossModelMsg, counters: Counters, *, from_start: bool = False) -> None:
        self.counters = counters
        self.attitude = AttitudeBuffer(settings.max_attitude_age_ns)
        self.attitude_wait_s = settings.max_attitude_age
        self.models = ModelSchedule()
        self.models.add(model, 0 if from_start else model.in_force_from_ns)
        engine_settings = filter_settings(site, settings)
        self.formations = {f.name: FormationFusion(site, f, self.attitude, engine_settings,
                                                   self.models, model, settings.epoch_timeout,
                                                   counters)
                           for f in formations}
        self._formation_of_node = {node: f.name for f in formations for node in f.nodes}
        self.clock_ns: int | None = None
        """The attitude clock: the newest t_ns of the attitude samples taken so far."""
        self._clock_moved_at: float | None = None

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

    def rss(self, payload: object, now: float) -> list[Estimate]:
        """Take one RssBatch payload; the estimates of the rounds it released."""
        self.counters.add("batches")
        try:
            batch = decode(RssBatch, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return []
        formation = self.formations.get(batch.formation)
        if formation is None:
            self.counters.drop("unknown_formation", f"RSS batch of {batch.formation!r}")
            return []
        return formation.add(batch, now)

    def attitude_sample(self, payload: object, now: float) -> list[Estimate]:
        """Take one AttitudeSample payload; the estimates of the rounds it released."""
        self.counters.add("attitude_samples")
        try:
            sample = decode(AttitudeSample, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return []
        formation = self.formations.get(self._formation_of_node.get(sample.node, ""))
        if formation is None or formation.name != sample.formation:
            self.counters.drop("unknown_formation",
                               f"attitude of {sample.node!r} in {sample.formation!r}")
            return []
        self.attitude.add(sample.node, sample.t_ns, sample.roll, sample.pitch, sample.yaw)
        self._tick_clock(sample.t_ns, now)
        return formation.release(self.clock_ns)

    def release_due(self, now: float) -> list[Estimate]:
        """What time alone releases: idle rounds closed, rounds whose attitude waited past the
        maximum age by the attitude clock, and — after `attitude_wait_s` of wall time without a
        newer attitude sample — every waiting round."""
        silent = (self._clock_moved_at is not None
                  and now - self._clock_moved_at >= self.attitude_wait_s)
        estimates = []
        for formation in self.formations.values():
            estimates += formation.close_if_idle(now)
            estimates += formation.release_all() if silent else formation.release(self.clock_ns)
        return estimates

    def flush(self) -> list[Estimate]:
        """Every open and waiting round, fused with what has arrived (the fuser is stopping)."""
        return [e for f in self.formations.values() for e in f.flush()]

    def _tick_clock(self, t_ns: int, now: float) -> None:
        if self.clock_ns is None or t_ns > self.clock_ns:
            self.clock_ns = t_ns
            self._clock_moved_at = now
