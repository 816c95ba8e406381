"""Choose tracking settings from recordings with ground truth, and write the settings file that
`cofuse track --settings` and `cofuse fuse --settings` read (docs/tuning.md).

What it chooses, each over a fixed grid (Q_GRID, ROBUST_GRID, SIGMA_SCALES, WINDOW_GRID):
  q           white-noise acceleration intensity, m²/s³: 0.005 0.01 0.02 0.05 0.1 0.2 0.5 1 2
  robust      the robust update and its threshold: none; huber with k = 1, 1.5, 2, 3; gate with
              the χ²(1) probability 0.95, 0.99, 0.999
  sigma_db    the measurement noise, as 0.5, 0.75, 1, 1.5 or 2 times the model's sigma, when
              every model in play has the same sigma (a settings file holds one number in dB)
  window      the grouping window, s: 0.25 0.5 0.75 1 1.5 2 — only when some recording's
              readings are grouped in windows: no beacon_seq and not in instants
              (shared/recording/to_messages.synchronous)
Every other key is written as the starting settings have it.

Criterion: the tracker's mean position error on the recordings themselves, against their truth
(the error `cofuse track` reports: --error, auto by default), on every scored epoch. With several
recordings, the mean over them of each one's mean error divided by its mean error with the
starting settings, so that a recording with larger errors does not outweigh the others. Why the
error and not the innovation likelihood: the likelihood assumes white measurement errors, and
real RSS errors belong to places (on the Kolakowski calibration set the residuals' correlation is
still 0.4-0.7 after 3 s): a filter that follows such errors predicts the next reading well, so
the likelihood tends to reward it, while following them moves the track off the truth; and the
error is what a user reads off the report.

Search: coordinate descent from the starting settings (the defaults, or --settings FILE) over the
coordinates in the order above, two passes, each point tracked once; a value replaces the
current one only with a strictly lower figure, so the search is deterministic and never ends
worse than its start (services/tune/search.py). Every setting tried is printed with its figure.
Tuning on a recording and reporting on the same recording overstates the accuracy: choose the
settings on calibration recordings and report on others.

examples (docs/tuning.md, docs/real-data.md):
  cofuse tune rec/kolakowski/calibration --model rec/kolakowski/model.json --out kolakowski.toml
  cofuse track rec/kolakowski/robot --model rec/kolakowski/model.json --settings kolakowski.toml
  cofuse tune rec/kolakowski/calibration rec/scanners --model rec/kolakowski/model.json \\
      --model rec/scanners/model.json --out both.toml --json tune.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import msgspec

from cofuse.services.track.cli import DEFAULT_MAX_GAP_S, add_error_argument, positive
from cofuse.services.track.offline import (
    OfflineConfig,
    RecordingModels,
    TrackingError,
    recording_models,
    track_recording,
)
from cofuse.services.track.report import ErrorStats, horizontal_error, pooled, score
from cofuse.services.tune.search import (
    Coordinate,
    Point,
    SearchResult,
    Trial,
    coordinate_descent,
)
from cofuse.shared.config import ConfigError
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.reader import Recording, load_recording
from cofuse.shared.recording.to_messages import synchronous
from cofuse.shared.tracking.settings import TrackingSettings, load_settings, write_settings

EXIT_INPUT = 2
PASSES = 2
Q_GRID = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
"""m²/s³: from a stiff filter (velocity wandering 0.07 m/s per second) to one that follows a
walker's turns at once (1.4 m/s per second)."""
HUBER_K = (1.0, 1.5, 2.0, 3.0)
GATE_PROBABILITY = (0.95, 0.99, 0.999)
ROBUST_GRID: tuple[tuple[str, float | None], ...] = (
    ("none", None), *(("huber", k) for k in HUBER_K), *(("gate", p) for p in GATE_PROBABILITY))
ROBUST_LABEL = {"huber": "k", "gate": "p"}
SIGMA_SCALES = (0.5, 0.75, 1.0, 1.5, 2.0)
WINDOW_GRID = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)
"""s: from about one reading per scanner at 3 Hz to several at 1 Hz."""


@dataclass(frozen=True)
class TuneConfig:
    recordings: tuple[Path, ...]
    models: tuple[Path, ...]
    """Empty (each recording's own model) or one per recording."""
    out: Path
    start: Path | None
    error: str
    truth_max_gap_s: float
    json: Path | None


@dataclass(frozen=True)
class Subject:
    """One recording to tune on, with its models and how its readings are grouped."""

    path: Path
    recording: Recording
    models: RecordingModels
    windowed: bool
    horizontal: bool


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recordings", type=Path, nargs="+", metavar="REC",
                        help="recording folder(s) with truth.csv (docs/recording-format.md); "
                             "with several, one setting is chosen for all of them")
    parser.add_argument("--out", type=Path, required=True, metavar="SETTINGS",
                        help="settings file to write (TOML, every key)")
    parser.add_argument("--model", type=Path, action="append", default=[], metavar="FILE",
                        help="path-loss model JSON (`cofuse calibrate-offline`); give it once "
                             "per recording, in their order, or not at all (each recording's "
                             "model.json and model-updates.jsonl)")
    parser.add_argument("--settings", type=Path, metavar="FILE",
                        help="start from these settings (default: the defaults); keys not "
                             "tuned are written as they are")
    add_error_argument(parser)
    parser.add_argument("--truth-max-gap", type=positive, default=DEFAULT_MAX_GAP_S, metavar="S",
                        help="score an epoch only if truth samples lie within S seconds on both "
                             f"sides (default {DEFAULT_MAX_GAP_S})")
    parser.add_argument("--json", type=Path, metavar="PATH",
                        help="write every setting tried, its figures and the choice as JSON")


def run(args: argparse.Namespace) -> int:
    return main(TuneConfig(tuple(args.recordings), tuple(args.model), args.out, args.settings,
                           args.error, args.truth_max_gap, args.json))


def windowed(recording: Recording, settings: TrackingSettings) -> bool:
    """Whether the tracker groups this recording's readings in windows (rss_batches)."""
    if settings.grouping != "auto":
        return settings.grouping == "window"
    return recording.rss.beacon_seq is None and not synchronous(recording)


def coordinates(start: TrackingSettings, subjects: list[Subject]) -> tuple[Point, list[Coordinate],
                                                                           list[str]]:
    """The starting point, the coordinates to search, and a note for each setting not tuned."""
    threshold = {"huber": start.huber_k, "gate": start.gate_probability, "none": None}
    point: Point = {"q": start.q, "robust": (start.robust, threshold[start.robust])}
    found = [Coordinate("q", Q_GRID), Coordinate("robust", ROBUST_GRID)]
    notes = []
    sigmas = set().union(*(s.models.sigmas for s in subjects))
    if start.sigma_db is not None or len(sigmas) == 1:
        point["sigma_scale"] = 1.0
        found.append(Coordinate("sigma_scale", SIGMA_SCALES))
    else:
        notes.append("sigma_db not tuned: the models' sigmas differ "
                     f"({', '.join(f'{s:.2f}' for s in sorted(sigmas))} dB) and a settings file "
                     "holds one value in dB; each model's own is used")
    if any(s.windowed for s in subjects):
        point["window"] = start.window
        found.append(Coordinate("window", WINDOW_GRID))
    else:
        notes.append("window not tuned: no recording is grouped in windows (each has a "
                     "beacon_seq or readings in instants)")
    return point, found, notes


def settings_at(point: Point, start: TrackingSettings, base_sigma: float | None
                ) -> TrackingSettings:
    robust, threshold = point["robust"]
    changes: dict[str, object] = {"q": point["q"], "robust": robust}
    if robust == "huber":
        changes["huber_k"] = threshold
    elif robust == "gate":
        changes["gate_probability"] = threshold
    scale = point.get("sigma_scale", 1.0)
    if scale != 1.0:
        changes["sigma_db"] = round(scale * base_sigma, 3)
    if "window" in point:
        changes["window"] = point["window"]
    return msgspec.structs.replace(start, **changes)


def describe(point: Point, base_sigma: float | None) -> str:
    robust, threshold = point["robust"]
    parts = [f"q={point['q']:g}",
             "none" if robust == "none" else f"{robust} {ROBUST_LABEL[robust]}={threshold:g}"]
    if "sigma_scale" in point:
        parts.append(f"sigma×{point['sigma_scale']:g} ({point['sigma_scale'] * base_sigma:.2f} dB)")
    if "window" in point:
        parts.append(f"window={point['window']:g} s")
    return ", ".join(parts)


class Evaluator:
    """Tracks the recordings at a point and gives the criterion; each (recording, settings)
    is tracked once (a recording that is not windowed does not depend on the window)."""

    def __init__(self, subjects: list[Subject], start: TrackingSettings,
                 base_sigma: float | None, max_gap_ns: int) -> None:
        self.subjects, self.start, self.base_sigma = subjects, start, base_sigma
        self.max_gap_ns = max_gap_ns
        self._stats: dict[tuple[int, TrackingSettings], ErrorStats] = {}
        self.normalisers: list[float] = []
        """Each recording's mean error with the starting settings."""

    def stats(self, point: Point) -> list[ErrorStats]:
        settings = settings_at(point, self.start, self.base_sigma)
        out = []
        for k, s in enumerate(self.subjects):
            relevant = settings if s.windowed else msgspec.structs.replace(
                settings, window=self.start.window)
            if (k, relevant) not in self._stats:
                run = track_recording(s.recording, s.models.model, s.models.updates,
                                      OfflineConfig(relevant, links=False))
                scores = score(s.recording, run, self.max_gap_ns, s.horizontal,
                               baselines_too=False)
                self._stats[k, relevant] = pooled(scores)["tracker"]
            out.append(self._stats[k, relevant])
        return out

    def __call__(self, point: Point) -> float:
        means = [s.mean for s in self.stats(point)]
        if len(means) == 1:
            return means[0]
        return sum(m / n for m, n in zip(means, self.normalisers)) / len(means)


def load_subjects(config: TuneConfig, start: TrackingSettings) -> list[Subject]:
    if config.models and len(config.models) != len(config.recordings):
        raise TrackingError(f"--model given {len(config.models)} time(s) for "
                            f"{len(config.recordings)} recording(s): give it once per recording, "
                            "in their order, or not at all")
    subjects = []
    for k, path in enumerate(config.recordings):
        recording = load_recording(path)
        if not recording.truth:
            raise TrackingError(f"{path} has no truth.csv: tuning needs ground truth")
        models = recording_models(recording, config.models[k] if config.models else None)
        subjects.append(Subject(path, recording, models, windowed(recording, start),
                                horizontal_error(recording, config.error)))
    return subjects


def main(config: TuneConfig) -> int:
    try:
        start = load_settings(config.start, {})
        subjects = load_subjects(config, start)
    except (ConfigError, RecordingError, TrackingError) as exc:
        print(f"cofuse tune: {exc}", file=sys.stderr)
        return EXIT_INPUT
    point, found, notes = coordinates(start, subjects)
    sigmas = set().union(*(s.models.sigmas for s in subjects))
    base_sigma = start.sigma_db if start.sigma_db is not None else min(sigmas)
    evaluate = Evaluator(subjects, start, base_sigma, round(config.truth_max_gap_s * 1e9))
    for s, stats in zip(subjects, evaluate.stats(point)):
        if not stats.epochs:
            print(f"cofuse tune: no epoch of {s.path} could be scored against its truth (no "
                  "estimate within --truth-max-gap of a truth sample)", file=sys.stderr)
            return EXIT_INPUT
        evaluate.normalisers.append(stats.mean)
    several = len(subjects) > 1
    criterion = ("mean over the recordings of mean error / mean error with the starting "
                 "settings" if several else "mean error (m)")
    for s in subjects:
        print(f"{s.path}: model {s.models.source} (sigma "
              f"{', '.join(f'{x:.2f}' for x in sorted(s.models.sigmas))} dB), "
              f"{'grouped in windows' if s.windowed else 'rounds'}, error "
              f"{'horizontal' if s.horizontal else 'full'}")
    for note in notes:
        print(f"  {note}")
    print(f"criterion: {criterion}; coordinate descent over {', '.join(c.name for c in found)}, "
          f"{PASSES} passes")

    def show(trial: Trial) -> None:
        figures = evaluate.stats(trial.point)
        where = "start" if trial.pass_ == 0 else f"pass {trial.pass_}, {trial.coordinate}"
        detail = "; ".join(f"{f.mean:.3f} / {f.p90:.3f} m" for f in figures)
        value = f"{trial.figure:.4f} ({detail})" if several else f"{detail}"
        print(f"  {where:<22} {describe(trial.point, base_sigma):<52} {value}", flush=True)

    print(f"  {'sweep':<22} {'setting':<52} {'criterion (' if several else ''}mean / p90"
          f"{' per recording)' if several else ''}")
    result = coordinate_descent(point, found, evaluate, PASSES, show)
    chosen = settings_at(result.best, start, base_sigma)
    write_settings(config.out, chosen)
    before, after = evaluate.stats(point), evaluate.stats(result.best)
    print(f"chosen after {len(result.trials)} settings tried in {result.passes} pass(es): "
          f"{describe(result.best, base_sigma)}")
    for s, b, a in zip(subjects, before, after):
        print(f"  {s.path}: mean {a.mean:.3f} m, p90 {a.p90:.3f} m (starting settings "
              f"{b.mean:.3f} m, {b.p90:.3f} m)")
    print(f"wrote {config.out}")
    if config.json:
        write_json(config, subjects, evaluate, result, chosen, criterion, base_sigma)
    return 0


def write_json(config: TuneConfig, subjects: list[Subject], evaluate: Evaluator,
               result: SearchResult,
               chosen: TrackingSettings, criterion: str, base_sigma: float | None) -> None:
    def figures(point: Point) -> list[dict]:
        return [asdict(f) for f in evaluate.stats(point)]

    report = {
        "criterion": criterion,
        "recordings": [{"path": str(s.path), "model": s.models.source, "windowed": s.windowed,
                        "error": "horizontal" if s.horizontal else "full"} for s in subjects],
        "trials": [{"pass": t.pass_, "coordinate": t.coordinate,
                    "setting": describe(t.point, base_sigma),
                    "settings": msgspec.to_builtins(settings_at(t.point, evaluate.start,
                                                                base_sigma)),
                    "figure": t.figure if math.isfinite(t.figure) else None,
                    "recordings": figures(t.point)} for t in result.trials],
        "start_figure": result.start_figure,
        "figure": result.figure,
        "chosen": msgspec.to_builtins(chosen),
        "chosen_recordings": figures(result.best),
    }
    config.json.parent.mkdir(parents=True, exist_ok=True)
    config.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
