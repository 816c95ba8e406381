"""The fuser's work without any transport: decoded RSS batches and attitude samples in, Estimates
out, one `FormationFusion` (EpochAssembler + FormationTracker of shared/tracker.py) per formation.

`cofuse fuse` feeds it payloads in arrival order from its Zenoh inbox; the unit tests feed it
bytes. Everything that is dropped is counted in the service's Counters (logged once per reason):

- `malformed`        — a payload that is not a valid message (it never reaches the filter);
- `unknown_formation`— a batch or attitude of a formation this fuser does not run;
- `dropped_late`     — a batch of a beacon round already fused, or a round older than the
                       formation's last update (a filter only moves forward in time);
- `duplicate_batch`, `unknown_node`, `unknown_rn`, `bad_reading` — see EpochAssembler;
- `silent_epochs`    — a round without a single usable reading.

and what happens: `batches`, `attitude_samples`, `epochs` (rounds assembled), `partial_epochs`
(rounds fused with a node missing), `estimates`, `attitude_stale` (estimates made without a fresh
attitude, in formations of two or more nodes).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import msgspec

from cofuse.services.fuse.settings import FuseSettings
from cofuse.shared.config import Formation, SiteConfig
from cofuse.shared.ekf import FilterSettings, RobustUpdate
from cofuse.shared.messages import AttitudeSample, Estimate, MessageError, PathLossModelMsg, RssBatch, decode
from cofuse.shared.service import Counters
from cofuse.shared.tracker import AttitudeBuffer, Epoch, EpochAssembler, FormationTracker, model_for_formation


def filter_settings(site: SiteConfig, settings: FuseSettings) -> FilterSettings:
    robust = RobustUpdate(kind=settings.robust, huber_k=settings.huber_k,
                          gate_probability=settings.gate_probability)
    return FilterSettings(D=site.dim, q=settings.q, robust=robust)


class FormationFusion:
    """One formation: its beacon rounds assembled into epochs and fused by its own track."""

    # Counters of the assembler and tracker that this class reports as drops (logged once).
    _DROPS = ("dropped_late", "duplicate_batch", "unknown_node", "unknown_rn", "bad_reading",
              "silent_epochs")

    def __init__(self, site: SiteConfig, formation: Formation, attitude: AttitudeBuffer,
                 settings: FilterSettings, model: PathLossModelMsg, epoch_timeout_s: float,
                 counters: Counters) -> None:
        self.name = formation.name
        self.nodes = tuple(formation.nodes)
        self.rn_names = tuple(rn.name for rn in site.reference_nodes)
        self.counters = counters
        self.epoch_timeout_s = epoch_timeout_s
        self.assembler = EpochAssembler(formation.name, self.nodes, self.rn_names, attitude)
        path_loss, bias = model_for_formation(model, self.rn_names, self.nodes)
        self.tracker = FormationTracker(settings, [rn.position for rn in site.reference_nodes],
                                        formation.body_offsets, path_loss, bias,
                                        formation=formation.name)
        self._idle_deadline: float | None = None
        self._reported = dict.fromkeys(self._DROPS + ("partial_epochs",), 0)

    def set_model(self, model: PathLossModelMsg) -> None:
        """Use `model` from the next update on; the track continues where it is."""
        self.tracker.set_path_loss(*model_for_formation(model, self.rn_names, self.nodes))

    def add(self, batch: RssBatch, now: float) -> list[Estimate]:
        """Fuse the rounds `batch` completes; `now` (monotonic seconds) starts the idle timer."""
        self._idle_deadline = now + self.epoch_timeout_s
        return self._fuse(self.assembler.add(batch))

    def flush_if_idle(self, now: float) -> list[Estimate]:
        """Fuse the open round, however incomplete, once no batch came for `epoch_timeout_s`."""
        if self._idle_deadline is None or now < self._idle_deadline:
            return []
        self._idle_deadline = None
        return self._fuse(self.assembler.flush())

    def _fuse(self, epochs: Iterable[Epoch]) -> list[Estimate]:
        estimates = []
        for epoch in epochs:
            self.counters.add("epochs")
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
        totals = {"dropped_late": a.late_batch + t.dropped_old, "duplicate_batch": a.duplicate_batch,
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
    """Every formation this fuser runs, sharing one attitude buffer (node names are unique)."""

    def __init__(self, site: SiteConfig, formations: Sequence[Formation], settings: FuseSettings,
                 model: PathLossModelMsg, counters: Counters) -> None:
        self.counters = counters
        self.attitude = AttitudeBuffer(settings.max_attitude_age_ns)
        engine_settings = filter_settings(site, settings)
        self.formations = {f.name: FormationFusion(site, f, self.attitude, engine_settings, model,
                                                   settings.epoch_timeout, counters)
                           for f in formations}
        self._formation_of_node = {node: f.name for f in formations for node in f.nodes}

    def set_model(self, model: PathLossModelMsg) -> None:
        for formation in self.formations.values():
            formation.set_model(model)

    def rss(self, payload: object, now: float) -> list[Estimate]:
        """Take one RssBatch payload; the estimates of the rounds it completed."""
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

    def attitude_sample(self, payload: object) -> None:
        self.counters.add("attitude_samples")
        try:
            sample = decode(AttitudeSample, payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return
        if self._formation_of_node.get(sample.node) != sample.formation:
            self.counters.drop("unknown_formation",
                               f"attitude of {sample.node!r} in {sample.formation!r}")
            return
        self.attitude.add(sample.node, sample.t_ns, sample.roll, sample.pitch, sample.yaw)

    def flush_idle(self, now: float) -> list[Estimate]:
        return [e for f in self.formations.values() for e in f.flush_if_idle(now)]

