"""What `cofuse fuse` and `cofuse track` both build from a settings file, and the counters
both report by the same names."""

from __future__ import annotations

from dataclasses import dataclass

from cofuse.shared.ekf import (
    FilterSettings,
    RobustUpdate,
)
from cofuse.shared.tracking.assembler import (
    EpochAssembler,
)
from cofuse.shared.tracking.formation import (
    FormationTracker,
    StartSettings,
)
from cofuse.shared.tracking.rounds import (
    GroupingSettings,
)
from cofuse.shared.tracking.settings import TrackingSettings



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
    "rolled_back": "updates undone: the next epoch was older (the undone one was stamped ahead)",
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
            "missing_rounds": r.missing_rounds,
            "pooled_epochs": t.pooled,
            "track_starts": t.starts, "restarts": t.restarts, "reinitialised": t.reinitialised,
            "unknown_node": a.unknown_node, "unknown_rn": a.unknown_rn,
            "bad_reading": a.bad_reading, "no_beacon_seq": a.no_beacon_seq,
            "late_readings": r.late, "dropped_late": t.dropped_old,
            "future_timestamp": t.future_timestamp, "diverged": t.diverged,
            "rolled_back": t.rolled_back,
            "silent_epochs": t.silent}
