"""Run the per-formation trackers of shared/tracker.py over a recording, in message-time order,
exactly as the live fuser would have received the same messages.

Events are merged by time; at equal times attitude and model updates come before the readings
they should apply to, and file order breaks the remaining ties, so a run is deterministic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cofuse.shared import pathloss
from cofuse.shared.ekf import FilterSettings, RssMeasurementModel
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording import (
    LinkModel,
    Recording,
    inter_formation_links,
    rss_batches,
)
from cofuse.shared.tracker import (
    AttitudeBuffer,
    Epoch,
    EpochAssembler,
    FloorOutline,
    FormationTracker,
    TrackEstimate,
    joint_link_update,
    model_for_formation,
)

_ATTITUDE, _MODEL, _RSS, _LINK = range(4)


class TrackingError(Exception):
    """The recording and the options cannot be tracked together (e.g. no model)."""


@dataclass(frozen=True)
class OfflineConfig:
    settings: FilterSettings
    attitude_max_age_ns: int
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


@dataclass(frozen=True)
class OfflineRun:
    formations: dict[str, FormationRun]
    cpu_s: float
    """CPU time of tracking (building the message stream and fusing it), not of loading."""
    links_fused: int
    links_rejected: int


def link_path_loss(link: LinkModel) -> pathloss.LogDistance:
    return pathloss.LogDistance(A=link.A, n=link.n, sigma=link.sigma, d0=link.d0)


def height_delta(recording: Recording, formation: str) -> np.ndarray | None:
    site = recording.site
    nodes = site.node_heights(formation)
    return None if nodes is None else nodes[:, None] - site.rn_heights[None, :]


def floor_outline(recording: Recording) -> FloorOutline | None:
    vertices = recording.site.outline_vertices
    return None if vertices is None else FloorOutline(vertices)


def track_recording(recording: Recording, model: PathLossModelMsg,
                    model_updates: tuple[PathLossModelMsg, ...], config: OfflineConfig,
                    link_model: LinkModel | None = None) -> OfflineRun:
    """Track every formation of `recording`, starting with `model` and switching to each of
    `model_updates` at its t_ns."""
    site = recording.site
    if config.links and link_model is None:
        raise TrackingError("fusing links between formations needs a model with `mn_link` "
                            "(fit one with `cofuse calibrate-offline` on a recording whose "
                            "mobile nodes heard each other)")
    started = time.process_time()
    buffer = AttitudeBuffer(config.attitude_max_age_ns)
    outline = floor_outline(recording)
    runs: dict[str, FormationRun] = {}
    for formation in site.formations:
        run = FormationRun(formation.name, tuple(formation.nodes))
        path_loss, bias = model_for_formation(model, site.rn_names, formation.nodes)
        run.tracker = FormationTracker(config.settings, site.rn_positions,
                                       site.body_offsets(formation.name), path_loss, bias,
                                       height_delta=height_delta(recording, formation.name),
                                       formation=formation.name, outline=outline)
        run.assembler = EpochAssembler(formation.name, formation.nodes, site.rn_names, buffer)
        runs[formation.name] = run

    events: list[tuple[int, int, int, object]] = []
    for node, track in recording.attitude.items():
        events += [(int(t), _ATTITUDE, i, (node, track.values[i]))
                   for i, t in enumerate(track.t_ns)]
    events += [(m.t_ns, _MODEL, i, m) for i, m in enumerate(model_updates)]
    events += [(b.t_ns, _RSS, i, b) for i, b in enumerate(rss_batches(recording))]
    if config.links:
        events += [(link.t_ns, _LINK, i, link)
                   for i, link in enumerate(inter_formation_links(recording))]
    events.sort(key=lambda e: e[:3])

    link_loss = link_path_loss(link_model) if config.links else None
    formation_of = site.formation_of_node
    fused = rejected = 0

    def fuse(run: FormationRun, epochs: list[Epoch]) -> None:
        for epoch in epochs:
            run.epochs.append(epoch)
            run.measurements.append(run.tracker.measurement)
            run.estimates.append(run.tracker.step(epoch))

    for t_ns, kind, _, payload in events:
        if kind == _ATTITUDE:
            node, (roll, pitch, yaw) = payload
            buffer.add(node, t_ns, roll, pitch, yaw)
        elif kind == _MODEL:
            for run in runs.values():
                run.tracker.set_path_loss(*model_for_formation(payload, site.rn_names, run.nodes))
        elif kind == _RSS:
            run = runs[payload.formation]
            fuse(run, run.assembler.add(payload))
        else:
            a = runs[formation_of[payload.node_a].name]
            b = runs[formation_of[payload.node_b].name]
            delta = 0.0
            if site.has_heights:
                delta = site.mn_heights[payload.node_a] - site.mn_heights[payload.node_b]
            report = joint_link_update(a.tracker, a.nodes.index(payload.node_a), b.tracker,
                                       b.nodes.index(payload.node_b), payload.t_ns,
                                       payload.rss_dbm, link_loss, config.settings.robust,
                                       height_delta=delta)
            fused += report.used
            rejected += not report.used
    for run in runs.values():
        fuse(run, run.assembler.flush())
    return OfflineRun(runs, time.process_time() - started, fused, rejected)
