"""What `cofuse record` does with each message it receives, without any transport: decode it,
check it against the site, and write it into the recording through shared/recording/writer.py.

| message            | written to                                                          |
|--------------------|---------------------------------------------------------------------|
| RssBatch           | rss.csv: a row per RN reading (receiver = the RN) and per peer      |
|                    | reading (receiver = the buddy MN), transmitter = the beacon's node, |
|                    | with its beacon_seq, so the beacon rounds re-assemble exactly       |
| CalibrationSamples | rss.csv: a row per RN-to-RN reading, with its beacon_seq            |
| AttitudeSample     | attitude.csv                                                        |
| GroundTruth        | truth.csv: the formation (its host) and each other node             |
| PathLossModelMsg   | model.json if it is already in force when no RSS batch has been     |
|                    | written yet (the model for the whole run), else model-updates.jsonl |
|                    | at its t_ns with its valid_from_ns                                  |
| Estimate           | estimates.csv (optional): what the live fuser published             |

A message that is malformed, names a node or formation the site does not have, or holds a value
the format cannot (an RSS outside [-120, 0) dBm, a wrong dimension) is dropped whole — never half
a batch — counted by reason and logged once. Models are kept only when fitted later than the
current one (`fitted_at_ns`), as the fuser does, so a model that reaches the recorder twice (a
query answer and a publication) is written once.

Times are checked against this host's clock by the fuser's rules (shared/clock.py), because one
far-off time would otherwise spoil the rest of the recording: a model "fitted" 100 years ahead
would make every genuine refit after it `models_not_newer`, and a row stamped years ahead would
be written (a replay would wait years for it) and would end its table's reordering: every later
row arriving out of order would be `late_rows`. A model with a
time more than a minute ahead (or a year behind) is dropped as `implausible_model`; any other
message stamped more than 2 s ahead as `ahead_of_clock`, more than a year behind as
`behind_clock`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

import msgspec
from cofuse.shared.clock import MAX_BEHIND_NS, READING_MAX_AHEAD_NS, check_time, check_times
from cofuse.shared.messages import (
    AttitudeSample,
    CalibrationSamples,
    Estimate,
    GroundTruth,
    MessageError,
    PathLossModelMsg,
    RssBatch,
    decode,
)
from cofuse.shared.recording.files import RSS_MAX_DBM, RSS_MIN_DBM
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.service import Counters
from cofuse.shared.site import Site

ESTIMATES_FILE = "estimates.csv"
ESTIMATE_COLUMNS = ("t_ns", "formation", "x", "y", "z", "vx", "vy", "vz", "std_x", "std_y",
                    "std_z", "readings_used", "readings_rejected", "attitude_age_ns",
                    "attitude_stale")
"""The columns of estimates.csv; the first thirteen are those of `cofuse track --out`, so a live
run and its offline tracking compare column by column."""

# Message kinds the recorder takes (the service's inbox items are (kind, payload)).
RSS, CALIBRATION, ATTITUDE, TRUTH, MODEL, ESTIMATE = (
    "rss", "calibration", "attitude", "truth", "model", "estimate")
MESSAGE_TYPES = {RSS: RssBatch, CALIBRATION: CalibrationSamples, ATTITUDE: AttitudeSample,
                 TRUTH: GroundTruth, MODEL: PathLossModelMsg, ESTIMATE: Estimate}
COUNTED = {RSS: "rss_batches", CALIBRATION: "calibration_reports", ATTITUDE: "attitude_samples",
           TRUTH: "truth_samples", MODEL: "models_received", ESTIMATE: "estimates"}
COUNTERS = (*COUNTED.values(), "models", "rss_rows")


class EstimateLog:
    """estimates.csv: one row per live Estimate in arrival order, floats exact (repr); z, vz
    and std_z are empty in a 2D site."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file = path.open("w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._csv.writerow(ESTIMATE_COLUMNS)
        self.rows = 0

    def write(self, estimate: Estimate) -> None:
        D = len(estimate.position)
        S = estimate.covariance_dim
        std = [math.sqrt(max(estimate.covariance[i * S + i], 0.0)) for i in range(D)]
        pad = [""] * (3 - D)
        self._csv.writerow([estimate.t_ns, estimate.formation,
                            *map(repr, map(float, estimate.position)), *pad,
                            *map(repr, map(float, estimate.velocity)), *pad,
                            *map(repr, std), *pad, estimate.readings_used,
                            estimate.readings_rejected, estimate.attitude_age_ns,
                            int(estimate.attitude_stale)])
        self.rows += 1

    def close(self) -> None:
        self._file.close()


class Recorder:
    """Writes the messages of a live pipeline into `writer` (opened with beacon_seq=True)."""

    def __init__(self, writer: RecordingWriter, counters: Counters,
                 estimates: EstimateLog | None = None, *,
                 clock: Callable[[], int] | None = None) -> None:
        self.clock = clock
        """This host's clock (ns since the epoch) that message times are checked against (see
        the module text); None: no check (a replay of an old recording keeps its times)."""
        self.writer = writer
        self.site: Site = writer.site
        self.counters = counters
        self.estimates = estimates
        self.model: PathLossModelMsg | None = None
        self._rss_started = False
        self._last_update_t = -1
        self._late_rows = 0
        self._rns = set(self.site.rn_names)
        self._mns = set(self.site.mn_names)
        self._formations = self.site.formation_by_name
        self._formation_of = {node: f.name for f in self.site.formations for node in f.nodes}

    def take(self, kind: str, payload: object) -> None:
        """Decode one payload of `kind` (RSS, ATTITUDE, ...) and write it, or drop it counted."""
        self.counters.add(COUNTED[kind])
        try:
            message = decode(MESSAGE_TYPES[kind], payload)
        except MessageError as exc:
            self.counters.drop("malformed", str(exc))
            return
        problem = self._implausible_time(kind, message)
        if problem is None:
            problem = getattr(self, f"_write_{kind}")(message)
        if problem is not None:
            reason, detail = problem
            self.counters.drop(reason, detail)
        late = self.writer.late_rows
        if late > self._late_rows:
            self.counters.drop("late_rows", "a row arrived later than --reorder-window behind "
                                            "the newest one", n=late - self._late_rows)
            self._late_rows = late

    def _implausible_time(self, kind: str, message) -> tuple[str, str] | None:
        """(reason, detail) if `message`'s times are too far from this host's clock, else None."""
        if self.clock is None:
            return None
        now_ns = self.clock()
        if kind == MODEL:
            problem = check_times(now_ns, t_ns=message.t_ns, fitted_at_ns=message.fitted_at_ns,
                                  valid_from_ns=message.valid_from_ns)
            return None if problem is None else (
                "implausible_model", f"a path-loss model whose {problem}")
        times = [message.t_ns, *message.reading_times()] if kind == RSS else [message.t_ns]
        newest, oldest = max(times), min(times)
        if newest - now_ns > READING_MAX_AHEAD_NS:
            return "ahead_of_clock", f"{COUNTED[kind]} stamped " + check_time(
                newest, now_ns, max_ahead_ns=READING_MAX_AHEAD_NS)
        if now_ns - oldest > MAX_BEHIND_NS:
            return "behind_clock", f"{COUNTED[kind]} stamped " + check_time(oldest, now_ns)
        return None

    # Each _write_* returns None, or (reason, detail) when the message was not written.

    def _write_rss(self, batch: RssBatch) -> tuple[str, str] | None:
        if self._formation_of.get(batch.node) != batch.formation:
            return "unknown_name", f"RSS batch of node {batch.node!r} in formation " \
                                   f"{batch.formation!r}"
        unknown = [rn for rn in batch.rn if rn not in self._rns]
        unknown += [p for p in batch.peer if self._formation_of.get(p) != batch.formation
                    or p == batch.node]
        if unknown:
            return "unknown_name", f"RSS batch of {batch.node!r} names {unknown[0]!r}"
        if not _readings(batch.rss_dbm) or not _readings(batch.peer_rss_dbm):
            return "out_of_range_rss", f"RSS batch of {batch.node!r} has a value outside " \
                                       f"[{RSS_MIN_DBM:g}, {RSS_MAX_DBM:g}) dBm"
        self.writer.write_rss_batch(batch)
        self._rss_started = True
        self.counters.add("rss_rows", len(batch.rn) + len(batch.peer))
        return None

    def _write_calibration(self, samples: CalibrationSamples) -> tuple[str, str] | None:
        unknown = [n for n in (*samples.tx, *samples.rx) if n not in self._rns]
        if unknown:
            return "unknown_name", f"calibration samples name {unknown[0]!r}"
        if any(tx == rx for tx, rx in zip(samples.tx, samples.rx)):
            return "self_reading", "a calibration sample of a node hearing itself"
        if not _readings(samples.rss_dbm):
            return "out_of_range_rss", "calibration samples with a value outside " \
                                       f"[{RSS_MIN_DBM:g}, {RSS_MAX_DBM:g}) dBm"
        for tx, rx, rss in zip(samples.tx, samples.rx, samples.rss_dbm):
            self.writer.write_rss(samples.t_ns, rx, tx, rss, samples.beacon_seq)
        self.counters.add("rss_rows", len(samples.tx))
        return None

    def _write_attitude(self, sample: AttitudeSample) -> tuple[str, str] | None:
        if self._formation_of.get(sample.node) != sample.formation:
            return "unknown_name", f"attitude of node {sample.node!r} in formation " \
                                   f"{sample.formation!r}"
        self.writer.write_attitude(sample.t_ns, sample.node, sample.roll, sample.pitch,
                                   sample.yaw)
        return None

    def _write_truth(self, truth: GroundTruth) -> tuple[str, str] | None:
        formation = self._formations.get(truth.formation)
        if formation is None:
            return "unknown_name", f"ground truth of formation {truth.formation!r}"
        if len(truth.position) != self.site.dim:
            return "wrong_dimension", f"{len(truth.position)}-D ground truth in a " \
                                      f"{self.site.dim}-D site"
        strangers = [n for n in truth.node if n not in formation.nodes]
        if strangers:
            return "unknown_name", f"ground truth of {truth.formation!r} names {strangers[0]!r}"
        self.writer.write_truth(truth.t_ns, truth.formation, truth.position)
        for node, position in zip(truth.node, truth.node_position):
            if node != formation.nodes[0]:  # the host is the formation's own row
                self.writer.write_truth(truth.t_ns, node, position)
        return None

    def _write_model(self, model: PathLossModelMsg) -> tuple[str, str] | None:
        if self.model is not None and model.fitted_at_ns <= self.model.fitted_at_ns:
            self.counters.add("models_not_newer")
            return None
        model = self._storable(model)
        if not self._rss_started and self._last_update_t < 0 \
                and model.in_force_from_ns <= model.t_ns:
            # In force from the start: no reading came before it. A fresh fit, valid from a
            # round still to come, is an update, so that `cofuse track` starts where the live
            # fuser did.
            self.writer.write_model(model)
        else:
            # Updates must be in time order in the file; a newer fit whose publication was
            # overtaken by an older one's (a query answer) takes effect when it arrived.
            if model.t_ns < self._last_update_t:
                model = msgspec.structs.replace(model, t_ns=self._last_update_t)
            self.writer.write_model_update(model)
            self._last_update_t = model.t_ns
        self.model = model
        self.counters.add("models")
        return None

    def _storable(self, model: PathLossModelMsg) -> PathLossModelMsg:
        """`model` without the offsets a recording's model.json cannot hold (the loader refuses
        them): it keeps receive offsets of reference nodes and transmit offsets of mobile nodes,
        the only ones a tracker applies to anchor readings."""
        rx = {k: v for k, v in model.rx_offsets.items() if k in self._rns}
        tx = {k: v for k, v in model.tx_offsets.items() if k in self._mns}
        dropped = (len(model.rx_offsets) - len(rx)) + (len(model.tx_offsets) - len(tx))
        if not dropped:
            return model
        self.counters.drop("model_offsets_not_recorded",
                           "the recording format keeps receive offsets of reference nodes and "
                           "transmit offsets of mobile nodes only", n=dropped)
        return msgspec.structs.replace(model, rx_offsets=rx, tx_offsets=tx)

    def _write_estimate(self, estimate: Estimate) -> tuple[str, str] | None:
        if self.estimates is None:
            return None
        if estimate.formation not in self._formations:
            return "unknown_name", f"estimate of formation {estimate.formation!r}"
        self.estimates.write(estimate)
        return None


def _readings(values: list[float]) -> bool:
    return all(RSS_MIN_DBM <= v < RSS_MAX_DBM for v in values)
