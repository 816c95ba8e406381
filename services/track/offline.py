"""Run the per-formation trackers of shared/tracking/ over a recording, in message-time order,
exactly as the live fuser would have received the same messages.

Events are merged by time; at equal times attitude comes before the readings, and file order
breaks the remaining ties, so a run is deterministic. A round waits for its attitude exactly as
shared/tracking/assembler.EpochAssembler says, the attitude clock being the latest attitude sample's time.
Models follow a ModelSchedule as in the live fuser: model.json (or --model) for every round,
each update from its `valid_from_ns` on (its `t_ns` when it has none); rounds before the first
model comes into force are not tracked, as the live fuser drops them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from cofuse.shared import pathloss
from cofuse.shared.ekf import RssMeasurementModel
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording.model_file import LinkModel, load_model
from cofuse.shared.recording.reader import Recording
from cofuse.shared.recording.to_messages import inter_formation_links, rss_batches
from cofuse.shared.tracking.assembler import Epoch, EpochAssembler
from cofuse.shared.tracking.attitude import AttitudeBuffer
from cofuse.shared.tracking.formation import FormationTracker, TrackEstimate
from cofuse.shared.tracking.links import joint_link_update
from cofuse.shared.tracking.measurement import model_for_formation
from cofuse.shared.tracking.pipeline import formation_counts, tracking_parts
from cofuse.shared.tracking.schedule import ModelSchedule
from cofuse.shared.tracking.settings import TrackingSettings

_ATTITUDE, _RSS, _LINK = range(3)


class TrackingError(Exception):
    """The recording and the options cannot be tracked together (e.g. no model)."""


@dataclass(frozen=True)
class OfflineConfig:
    settings: TrackingSettings
    links: bool
    """Fuse RSS readings between mobile nodes of different formations (joint update)."""


@dataclass
class FormationRun:
    """One formation's epochs and the tracker's estimate of each (None when dropped)."""

    name: str
    nodes: tuple[str, ...]
    epochs: list[Epoch] = field(default_factory=list)
    estimates: list[TrackEstimate | None] = field(default_factory=list)
    measurements: list[RssMeasurementModel] = field(default_factory=list)
    """The measurement model (path loss, bias, heights) in force at each epoch."""
    tracker: FormationTracker | None = None
    assembler: EpochAssembler | None = None
    before_model: int = 0
    """Epochs earlier than the first model's start, not tracked (the live fuser drops them)."""

    @property
    def counts(self) -> dict[str, int]:
        """Readings grouped, combined and dropped by reason (shared/tracking/pipeline.formation_counts)."""
        return formation_counts(self.assembler, self.tracker)


@dataclass(frozen=True)
class OfflineRun:
    formations: dict[str, FormationRun]
    cpu_s: float
    """CPU time of tracking (building the message stream and fusing it), not of loading."""
    links_fused: int
    links_rejected: int


def link_path_loss(link: LinkModel) -> pathloss.LogDistance:
    return pathloss.LogDistance(A=link.A, n=link.n, sigma=link.sigma, d0=link.d0)


def floor_outline(recording: Recording) -> FloorOutline | None:
    return FloorOutline.of(recording.site.outline_vertices)


def model_schedule(model: PathLossModelMsg | None,
                   model_updates: tuple[PathLossModelMsg, ...], sigma_db: float | None = None
                   ) -> ModelSchedule:
    """`model` in force for every round, each update from its `in_force_from_ns` on (with the
    measurement noise `sigma_db` in place of their sigma when given)."""
    schedule = ModelSchedule(sigma_db)
    if model is not None:
        schedule.add(model, 0)
    for update in model_updates:
        schedule.add(update, update.in_force_from_ns)
    return schedule


@dataclass(frozen=True)
class RecordingModels:
    """The path-loss models a recording is tracked with, and where they came from."""

    model: PathLossModelMsg | None
    """In force for the whole run (None: only the updates)."""
    updates: tuple[PathLossModelMsg, ...]
    source: str

    @property
    def first(self) -> PathLossModelMsg:
        return self.model or self.updates[0]

    @property
    def sigmas(self) -> set[float]:
        return {m.sigma for m in (self.model, *self.updates) if m is not None}


def recording_models(recording: Recording, model_file: Path | None) -> RecordingModels:
    """`model_file` (written by `cofuse calibrate-offline`) for the whole run when given, else
    the recording's own: model.json for the whole run and model-updates.jsonl, each update from
    its start, like the live fuser (without model.json nothing is tracked before the first update
    comes into force). TrackingError when there is none; RecordingError for a malformed file."""
    if model_file is not None:
        return RecordingModels(load_model(model_file), (), str(model_file))
    if recording.model is not None or recording.model_updates:
        name = "model.json" if recording.model is not None else "model-updates.jsonl"
        return RecordingModels(recording.model, recording.model_updates,
                               f"{recording.path}/{name}")
    raise TrackingError(f"{recording.path} has no model.json: give --model FILE (fit one with "
                        "`cofuse calibrate-offline`)")


def track_recording(recording: Recording, model: PathLossModelMsg | None,
                    model_updates: tuple[PathLossModelMsg, ...], config: OfflineConfig,
                    link_model: LinkModel | None = None) -> OfflineRun:
    """Track every formation of `recording` with `model` (None: none) in force from the start
    and each of `model_updates` from its `valid_from_ns` on."""
    site = recording.site
    if model is None and not model_updates:
        raise TrackingError(f"{recording.path} has no model: give --model FILE (fit one with "
                            "`cofuse calibrate-offline`)")
    if config.links and link_model is None:
        raise TrackingError("fusing links between formations needs a model with `mn_link` "
                            "(fit one with `cofuse calibrate-offline` on a recording whose "
                            "mobile nodes heard each other)")
    started = time.process_time()
    parts = tracking_parts(config.settings, site.dim)
    buffer = AttitudeBuffer(parts.attitude_max_age_ns)
    outline = floor_outline(recording)
    models = model_schedule(model, model_updates, parts.sigma_db)
    runs: dict[str, FormationRun] = {}
    for formation in site.formations:
        run = FormationRun(formation.name, tuple(formation.nodes))
        path_loss, bias = model_for_formation(models.first, site.rn_names, formation.nodes)
        run.tracker = FormationTracker(parts.filter, site.rn_positions,
                                       site.body_offsets(formation.name), path_loss, bias,
                                       height_delta=site.height_delta(formation.name),
                                       formation=formation.name, outline=outline,
                                       start=parts.start)
        run.assembler = EpochAssembler(formation.name, formation.nodes, site.rn_names, buffer,
                                       parts.grouping)
        runs[formation.name] = run

    events: list[tuple[int, int, int, object]] = []
    for node, track in recording.attitude.items():
        events += [(int(t), _ATTITUDE, i, (node, track.values[i]))
                   for i, t in enumerate(track.t_ns)]
    events += [(b.t_ns, _RSS, i, b)
               for i, b in enumerate(rss_batches(recording, grouping=config.settings.grouping))]
    if config.links:
        events += [(link.t_ns, _LINK, i, link)
                   for i, link in enumerate(inter_formation_links(recording))]
    events.sort(key=lambda e: e[:3])

    link_loss = link_path_loss(link_model) if config.links else None
    formation_of = site.formation_of_node
    rn_names = site.rn_names
    fused = rejected = 0

    def fuse(run: FormationRun, epochs: list[Epoch]) -> None:
        for epoch in epochs:
            in_force = models.at(epoch.t_ns)
            if in_force is None:
                run.before_model += 1
                continue
            run.tracker.use_model(in_force, rn_names, run.nodes)
            run.epochs.append(epoch)
            run.measurements.append(run.tracker.measurement)
            run.estimates.append(run.tracker.step(epoch))

    for t_ns, kind, _, payload in events:
        if kind == _ATTITUDE:
            node, (roll, pitch, yaw) = payload
            buffer.add(node, t_ns, roll, pitch, yaw)
            for run in runs.values():
                if run.assembler.held:
                    fuse(run, run.assembler.release(t_ns))
        elif kind == _RSS:
            run = runs[payload.formation]
            fuse(run, run.assembler.add(payload))
        else:
            a = runs[formation_of[payload.node_a].name]
            b = runs[formation_of[payload.node_b].name]
            # A link moves both tracks to its time: their earlier rounds go first, with the
            # attitude that has arrived (links are an offline extension; the live fuser has none).
            fuse(a, a.assembler.release_all())
            fuse(b, b.assembler.release_all())
            delta = 0.0
            if site.has_heights:
                delta = site.mn_heights[payload.node_a] - site.mn_heights[payload.node_b]
            report = joint_link_update(a.tracker, a.nodes.index(payload.node_a), b.tracker,
                                       b.nodes.index(payload.node_b), payload.t_ns,
                                       payload.rss_dbm, link_loss, parts.filter.robust,
                                       height_delta=delta)
            fused += report.used
            rejected += not report.used
    for run in runs.values():
        fuse(run, run.assembler.flush())
    return OfflineRun(runs, time.process_time() - started, fused, rejected)
