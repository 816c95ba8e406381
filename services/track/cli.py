"""Track a recording offline with the live fuser's per-formation code, as fast as the CPU
allows, and report the accuracy against its ground truth next to two per-epoch baselines
(non-linear least-squares multilateration and a weighted centroid) on the same readings.

The path-loss model is --model FILE (as written by `cofuse calibrate-offline` or published by
`cofuse calibrate`), else the recording's model.json (for the whole run) and model-updates.jsonl
(each from its `valid_from_ns` on, as the live fuser switches; without model.json, tracking
starts when the first update comes into force). Exit code 2 for a malformed recording or model
(the message names file, line and column).

The error scored by default (--error auto) is the one the truth can tell: x, y only when the
truth carries no real height (a 3D site whose truth z is one constant), every dimension
otherwise. A 2D site does not track height: its estimates (--out) leave z empty, even when its
nodes have mounting heights for the slant ranges. Settings: --settings FILE as `cofuse tune`
writes it (docs/tuning.md), each key overridden by its flag.

examples (docs/real-data.md):
  cofuse tune rec/kolakowski/calibration --model model.json --out kolakowski.toml
  cofuse track rec/kolakowski/robot --model model.json --settings kolakowski.toml \
      --plot cdf.png --out estimates.csv --json report.json --rerun-save run.rrd
  cofuse track rec/yu/canteen-2 --model yu.json --links   # fuse the phone-to-phone RSS too
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import msgspec
from cofuse.services.track.offline import (
    OfflineConfig,
    TrackingError,
    recording_models,
    track_recording,
)
from cofuse.services.track.report import (
    ERRORS,
    format_behaviour,
    format_counts,
    format_table,
    horizontal_error,
    pooled,
    report_dict,
    score,
    write_estimates,
    write_json,
    write_plot,
    write_rerun,
)
from cofuse.shared.config import ConfigError
from cofuse.shared.recording.files import SETTINGS_FILE, RecordingError
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.tracking.settings import (
    TrackingSettings,
    add_tracking_arguments,
    tracking_settings,
)

EXIT_INPUT = 2
DEFAULT_MAX_GAP_S = 1.0


def describe(settings: TrackingSettings) -> str:
    noise = f", sigma {settings.sigma_db:g} dB" if settings.sigma_db is not None else ""
    return (f"q={settings.q:g} m²/s³, robust {settings.robust}{noise}, grouping "
            f"{settings.grouping} (window {settings.window:g} s)")


@dataclass(frozen=True)
class TrackConfig:
    recording: Path
    model: Path | None
    settings: TrackingSettings
    links: bool
    truth_max_gap_s: float
    error: str
    """One of report.ERRORS; `auto` is resolved against the recording's truth."""
    out: Path | None
    json: Path | None
    plot: Path | None
    rerun_save: Path | None


def positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def add_error_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--error", choices=ERRORS, default="auto",
                        help="score the position error in every dimension of the site (full), "
                             "in x, y only (horizontal: a 3D track against a floor-plan truth), "
                             "or (auto, default) horizontal when the truth carries no real "
                             "height — a 3D site whose truth z is one constant, as an imported "
                             "robot's mast height — and full otherwise (a 2D site has only x, y)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="recording folder (docs/recording-format.md)")
    parser.add_argument("--model", type=Path,
                        help="path-loss model JSON for the whole recording (default: the "
                             "recording's model.json and model-updates.jsonl, each update from "
                             "its valid_from_ns on)")
    add_tracking_arguments(parser, live=False)
    parser.add_argument("--links", action="store_true",
                        help="also fuse RSS between mobile nodes of different formations (a "
                             "joint update of both tracks; needs a model with `mn_link`)")
    parser.add_argument("--truth-max-gap", type=positive, default=DEFAULT_MAX_GAP_S, metavar="S",
                        help="score an epoch only if truth samples lie within S seconds on both "
                             f"sides (default {DEFAULT_MAX_GAP_S})")
    add_error_argument(parser)
    parser.add_argument("--out", type=Path, help="write the estimates as CSV (t_ns, formation, "
                                                 "x, y, z, ...)")
    parser.add_argument("--json", type=Path, help="write the report as a JSON object")
    parser.add_argument("--plot", type=Path, help="write a PNG: error CDF and error over time")
    parser.add_argument("--rerun-save", type=Path, metavar="PATH",
                        help="write a Rerun .rrd with anchors, estimates, truth and errors")


def run(args: argparse.Namespace) -> int:
    if args.settings is None and (args.recording / SETTINGS_FILE).is_file():
        # A recording may carry the settings it was fused with live (`cofuse up --record`).
        args.settings = args.recording / SETTINGS_FILE
    try:
        settings = tracking_settings(args)
    except ConfigError as exc:
        print(f"cofuse track: {exc}", file=sys.stderr)
        return EXIT_INPUT
    return main(TrackConfig(
        recording=args.recording, model=args.model, settings=settings, links=args.links,
        truth_max_gap_s=args.truth_max_gap, error=args.error, out=args.out,
        json=args.json, plot=args.plot, rerun_save=args.rerun_save))


def main(config: TrackConfig) -> int:
    try:
        recording = load_recording(config.recording)
        models = recording_models(recording, config.model)
        first, source = models.first, models.source
        offline = OfflineConfig(config.settings, config.links)
        run = track_recording(recording, models.model, models.updates, offline,
                              getattr(first, "mn_link", None))
    except RecordingError as exc:
        print(f"cofuse track: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except TrackingError as exc:
        print(f"cofuse track: {exc}", file=sys.stderr)
        return EXIT_INPUT

    horizontal = horizontal_error(recording, config.error)
    scores = score(recording, run, int(config.truth_max_gap_s * 1e9), horizontal)
    epochs = sum(len(f.epochs) for f in run.formations.values())
    print(f"{config.recording}: {len(run.formations)} formation(s), {epochs} epochs tracked in "
          f"{run.cpu_s:.3f} s CPU; model {source} ({first.kind}, A={first.A:.2f} dBm, "
          f"n={first.n:.3f}, sigma={first.sigma:.2f} dB); {describe(config.settings)}"
          f"{', links fused' if config.links else ''}")
    before_model = sum(f.before_model for f in run.formations.values())
    if before_model:
        print(f"  {before_model} epochs before the first model came into force were not tracked "
              "(the live fuser drops them too)")
    if config.links:
        print(f"  phone-to-phone links: {run.links_fused} fused, {run.links_rejected} rejected "
              "or unusable")
    kind = ", horizontal" if horizontal else ""
    if config.error == "auto" and horizontal:
        print("  error in x, y only (--error auto: the truth's height is one constant, no "
              "measured height)")
    if not any(s.scored.any() for s in scores.values()):
        print("  no ground truth to score against")
    else:
        for name, s in scores.items():
            print(format_table(f"formation {name}: host position error{kind} (m)", s.stats,
                               s.skipped))
            print(format_behaviour(s.behaviour))
        if len(scores) > 1:
            print(format_table(f"all formations: host position error{kind} (m)", pooled(scores),
                               sum(s.skipped for s in scores.values())))
    for name, formation in run.formations.items():
        print(f"formation {name}:" if len(run.formations) > 1 else "", end="")
        print(format_counts(formation.counts))
    settings_record = msgspec.to_builtins(config.settings) | {
        "links": config.links, "model": source, "truth_max_gap_s": config.truth_max_gap_s,
        "error": "horizontal" if horizontal else "full"}
    if config.out:
        write_estimates(config.out, recording, run, scores)
    if config.json:
        write_json(config.json, report_dict(scores, run, settings_record))
    if config.plot:
        write_plot(config.plot, f"{config.recording} — {source}, {describe(config.settings)}",
                   scores)
    if config.rerun_save:
        write_rerun(config.rerun_save, recording, scores)
    return 0
