"""A recording as the messages a live pipeline carries, in the order they are published: the
transport-free half of `cofuse replay`.

| recording                      | message (key)                                              |
|--------------------------------|------------------------------------------------------------|
| rss.csv, MN <-> RN rows        | RssBatch per node per beacon (cofuse/{site}/rss/{formation}/{gateway}), |
|                                | grouped as shared/recording/to_messages.rss_batches does for `cofuse track` |
| rss.csv, RN <-> RN rows        | CalibrationSamples per report (cofuse/{site}/calibration/samples/{gateway}) |
| attitude.csv                   | AttitudeSample (cofuse/{site}/attitude/{formation}/{node}) |
| truth.csv                      | GroundTruth per formation (cofuse/{site}/truth/{formation}) |
| model.json                     | the initial PathLossModelMsg (cofuse/{site}/calibration/model), |
|                                | valid from the first message on (in force for the whole run) |
| model-updates.jsonl            | a PathLossModelMsg at each update's t_ns, with its recorded |
|                                | valid_from_ns (the round from which it applies)            |

Messages keep the recorded t_ns. At equal times, attitude comes before models, models before
readings (the order `cofuse track` fuses them in, so a fuser fed the replay and `cofuse track` see
the same sequence), and ground truth last; rows of one table keep their file order.

What the live wire has no message for is left out and counted: readings between mobile nodes of
different formations (an RssBatch's peers are buddies of one formation), and the truth of a
non-host node at an instant its formation has no truth of its own. The format records no true attitude, so
a GroundTruth carries the recorded IMU attitude nearest in time (zeros without one); its velocity
is the finite difference of the recorded truth positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec
import numpy as np
from cofuse.shared import keys
from cofuse.shared.messages import (
    AttitudeSample,
    CalibrationSamples,
    GroundTruth,
    PathLossModelMsg,
)
from cofuse.shared.recording.files import NO_SEQ
from cofuse.shared.recording.reader import Recording, Track
from cofuse.shared.recording.to_messages import inter_formation_links, rss_batches
from cofuse.shared.tracking.attitude import DEFAULT_ATTITUDE_MAX_AGE_NS
from cofuse.shared.tracking.formation import DEFAULT_RESTART_AFTER_NS
from cofuse.shared.tracking.rounds import SEQ_MODULUS

RSS, CALIBRATION, ATTITUDE, TRUTH, MODEL = "rss", "calibration", "attitude", "truth", "model"
RANK = {ATTITUDE: 0, MODEL: 1, CALIBRATION: 2, RSS: 3, TRUTH: 4}

LOOP_GAP_NS = DEFAULT_RESTART_AFTER_NS + 1_000_000_000
"""Message time between the end of one lap of a --loop and the start of the next: longer than a
fuser's silence before it starts a new track, so each lap is tracked afresh instead of a
constant-velocity track being dragged from where the recording ends to where it starts."""


@dataclass(frozen=True)
class Event:
    """One message to publish on `key`."""

    t_ns: int
    kind: str
    key: str
    message: msgspec.Struct


@dataclass(frozen=True)
class ReplayStream:
    site: str
    model_key: str
    initial_model: PathLossModelMsg | None
    """model.json: the model in force from the start, published before the first event."""
    events: tuple[Event, ...]
    """In publication order."""
    skipped: dict[str, int] = field(default_factory=dict)
    """Recorded items no live message carries, by reason."""

    @property
    def t_first(self) -> int:
        return self.events[0].t_ns if self.events else 0

    @property
    def t_last(self) -> int:
        return self.events[-1].t_ns if self.events else 0

    def count(self, kind: str) -> int:
        return sum(1 for e in self.events if e.kind == kind)


def wire_model(model: PathLossModelMsg) -> PathLossModelMsg:
    """The PathLossModelMsg fields of a model file (which may add `mn_link`)."""
    return PathLossModelMsg(**{name: getattr(model, name)
                               for name in PathLossModelMsg.__struct_fields__})


def build_stream(recording: Recording, site: str, gateway: str, *, models: bool = True
                 ) -> ReplayStream:
    """The messages of `recording` for site `site` (the key's first chunk), RSS and calibration
    samples as if from gateway `gateway`; without `models`, no model is published."""
    keys.check_chunk(site, "site")
    keys.check_chunk(gateway, "gateway")
    rec_site = recording.site
    formation_of = {node: f.name for f in rec_site.formations for node in f.nodes}
    events: list[Event] = []
    for batch in rss_batches(recording, gateway):
        events.append(Event(batch.t_ns, RSS, keys.rss(site, batch.formation, gateway), batch))
    events += _calibration_events(recording, site, gateway)
    for node, track in recording.attitude.items():
        key = keys.attitude(site, formation_of[node], node)
        for t, (roll, pitch, yaw) in zip(track.t_ns.tolist(), track.values.tolist()):
            events.append(Event(t, ATTITUDE, key, AttitudeSample(
                t_ns=t, formation=formation_of[node], node=node, roll=roll, pitch=pitch,
                yaw=yaw)))
    truth, skipped_truth = _truth_events(recording, site)
    events += truth
    model_key = keys.calibration_model(site)
    initial = None
    if models:
        initial = wire_model(recording.model) if recording.model is not None else None
        events += [Event(m.t_ns, MODEL, model_key, wire_model(m)) for m in recording.model_updates]
    events.sort(key=lambda e: (e.t_ns, RANK[e.kind]))  # stable: file order within a kind
    if initial is not None:  # model.json applies to every round, as `cofuse track` applies it
        initial = msgspec.structs.replace(initial, valid_from_ns=events[0].t_ns if events else 0)
    skipped = {"links_between_formations": len(inter_formation_links(recording)),
               "node_truth_not_carried": skipped_truth}
    return ReplayStream(site, model_key, initial, tuple(events),
                        {reason: n for reason, n in skipped.items() if n})


def _calibration_events(recording: Recording, site: str, gateway: str) -> list[Event]:
    """RN-to-RN rows as CalibrationSamples: one report per run of rows with the same t_ns (and
    beacon_seq), numbered in order when the recording has no beacon_seq."""
    rec_site = recording.site
    table = recording.rss
    n_rn = len(rec_site.reference_nodes)
    names = rec_site.node_names
    key = keys.calibration_samples(site, gateway)
    rows = np.nonzero((table.receiver < n_rn) & (table.transmitter < n_rn))[0]
    events: list[Event] = []
    report: dict | None = None

    def close() -> None:
        if report is not None:
            events.append(Event(report["t_ns"], CALIBRATION, key, CalibrationSamples(**report)))

    for k in rows.tolist():
        t = int(table.t_ns[k])
        seq = None if table.beacon_seq is None else int(table.beacon_seq[k])
        seq = None if seq == NO_SEQ else seq
        if report is None or report["t_ns"] != t or (seq is not None
                                                     and report["beacon_seq"] != seq):
            close()
            number = len(events) % SEQ_MODULUS if seq is None else seq
            report = {"t_ns": t, "gateway": gateway, "beacon_seq": number, "tx": [], "rx": [],
                      "distance_m": [], "rss_dbm": []}
        tx, rx = int(table.transmitter[k]), int(table.receiver[k])
        distance = rec_site.rn_distance(tx, rx)
        report["tx"].append(names[tx])
        report["rx"].append(names[rx])
        report["distance_m"].append(distance)
        report["rss_dbm"].append(float(table.rss_dbm[k]))
    close()
    return events


def _truth_events(recording: Recording, site: str) -> tuple[list[Event], int]:
    """GroundTruth of each formation with truth (its own, else its host node's), carrying the
    other nodes' truth recorded at the same instants; and the number of truth samples of
    non-host nodes that no GroundTruth carries (no truth of the formation at that instant)."""
    rec_site = recording.site
    events: list[Event] = []
    skipped = 0
    for formation in rec_site.formations:
        host = formation.nodes[0]
        track = recording.truth.get(formation.name) or recording.truth.get(host)
        others = {n: recording.truth[n] for n in formation.nodes[1:] if n in recording.truth}
        skipped += sum(len(other.t_ns) for other in others.values())
        if track is None:
            continue
        key = keys.truth(site, formation.name)
        velocities = _velocities(track)
        attitude = [recording.attitude[n] for n in formation.nodes if n in recording.attitude]
        for k, t in enumerate(track.t_ns.tolist()):
            nodes, positions = [host], [track.values[k].tolist()]
            for node, other in others.items():
                at = int(np.searchsorted(other.t_ns, t))
                if at < len(other.t_ns) and other.t_ns[at] == t:
                    nodes.append(node)
                    positions.append(other.values[at].tolist())
                    skipped -= 1
            roll, pitch, yaw = _nearest_attitude(attitude, t)
            events.append(Event(t, TRUTH, key, GroundTruth(
                t_ns=t, formation=formation.name, position=positions[0],
                velocity=velocities[k].tolist(), node=nodes, node_position=positions,
                roll=roll, pitch=pitch, yaw=yaw)))
    return events, skipped


def _velocities(track: Track) -> np.ndarray:
    """(T, D) finite-difference velocities of a truth track: central inside, one-sided at the
    ends, zero across samples at the same instant (and for a single sample)."""
    t, p = track.t_ns, track.values
    v = np.zeros_like(p)
    if len(t) < 2:
        return v
    before = np.concatenate(([0], np.arange(len(t) - 1)))
    after = np.concatenate((np.arange(1, len(t)), [len(t) - 1]))
    dt = (t[after] - t[before]).astype(float) * 1e-9  # integer differences: exact to the ns
    moving = dt > 0
    v[moving] = (p[after][moving] - p[before][moving]) / dt[moving, None]
    return v


def _nearest_attitude(tracks: list[Track], t_ns: int) -> tuple[float, float, float]:
    """The attitude sample nearest to t_ns of the first track (formation order, host first)
    that has one within the fuser's maximum attitude age, else zeros."""
    for track in tracks:
        at = int(np.searchsorted(track.t_ns, t_ns))
        best = None
        for i in (at - 1, at):
            if 0 <= i < len(track.t_ns):
                age = abs(int(track.t_ns[i]) - t_ns)
                if age <= DEFAULT_ATTITUDE_MAX_AGE_NS and (best is None or age < best[1]):
                    best = (i, age)
        if best is not None:
            roll, pitch, yaw = track.values[best[0]].tolist()
            return roll, pitch, yaw
    return 0.0, 0.0, 0.0


@dataclass(frozen=True)
class LoopPlan:
    """How lap k of `--loop` differs from the recording, so that every lap is news to a fuser:
    message times move on by k·lap_ns, each formation's beacon_seq (and the calibration reports')
    by k times its advance over the recording plus one, so lap k+1's first round comes right
    after lap k's last, and models' fitted_at_ns by k·fitted_step_ns, so each lap's models are
    newer than the last lap's."""

    lap_ns: int
    """Added to every message time, models' valid_from_ns included."""
    seq_step: dict[str, int]
    """Per formation; the calibration reports' under the key ''."""
    fitted_step_ns: int

    @classmethod
    def of(cls, stream: ReplayStream) -> LoopPlan:
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        fitted = [m.fitted_at_ns for m in [stream.initial_model] if m is not None]
        for event in stream.events:
            if event.kind in (RSS, CALIBRATION) and event.message.beacon_seq is not None:
                group = event.message.formation if event.kind == RSS else ""
                first.setdefault(group, event.message.beacon_seq)
                last[group] = event.message.beacon_seq
            elif event.kind == MODEL:
                fitted.append(event.message.fitted_at_ns)
        lap_ns = stream.t_last - stream.t_first + LOOP_GAP_NS
        steps = {g: (last[g] - first[g]) % SEQ_MODULUS + 1 for g in first}
        spread = max(fitted) - min(fitted) + 1 if fitted else 0
        return cls(lap_ns, steps, max(lap_ns, spread))

    def shift(self, event: Event, lap: int) -> Event:
        if lap == 0:
            return event
        message = self.shift_message(event.message, event.kind, lap)
        return Event(message.t_ns, event.kind, event.key, message)

    def shift_message(self, message: msgspec.Struct, kind: str, lap: int) -> msgspec.Struct:
        changes: dict[str, int] = {"t_ns": message.t_ns + lap * self.lap_ns}
        if kind in (RSS, CALIBRATION) and message.beacon_seq is not None:
            step = self.seq_step[message.formation if kind == RSS else ""]
            changes["beacon_seq"] = (message.beacon_seq + lap * step) % SEQ_MODULUS
        elif kind == MODEL:
            changes["fitted_at_ns"] = message.fitted_at_ns + lap * self.fitted_step_ns
            if message.valid_from_ns is not None:
                changes["valid_from_ns"] = message.valid_from_ns + lap * self.lap_ns
        return msgspec.structs.replace(message, **changes)

