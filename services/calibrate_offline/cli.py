"""Fit the path-loss model of a site from a recording with ground truth, whose node-to-anchor
distances are then known, and write it in the form `cofuse calibrate` publishes.

The fit is the log-distance model `RSS = A + g_j + t_i − 10 n log10(d/d0)` with a receive offset
g_j per reference node and a transmit offset t_i per mobile node (each set of mean zero), robust
(Huber then Tukey bisquare, σ from the MAD) so that obstructed links do not bias it. The command
prints the fit and compares it by BIC with simpler fits and the paper's models on the same
samples. Readings between mobile nodes of different formations, when the recording has any, get
their own log-distance fit (`mn_link` in the model file): those radios and antennas are not the
anchors'. The link fit is kept only when its distances span a factor of 1.5 and its exponent n is
between 1 and 6; a narrower span cannot tell A from n apart.

The model file is the JSON rendition of the wire PathLossModelMsg (kind, A, n, sigma, d0,
rx_offsets per RN, tx_offsets per MN, n_samples, residual_sigma, ...) plus the optional `mn_link`;
`cofuse track --model FILE` and `cofuse fuse --model FILE` read it. It is stamped with the time of
the last sample used, so the same recording always gives the same file.

example:
  cofuse calibrate-offline rec/calibration --out model.json
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cofuse.services.calibrate_offline.samples import Samples, collect
from cofuse.shared import pathloss
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.model_file import LinkModel, ModelFile, format_model
from cofuse.shared.recording.reader import load_recording

EXIT_INPUT = 2
PAPER_RANGE_M = 8.1
# A link model is only trusted when its samples span enough distance to separate A from n
# (a factor of 1.5 is 3.5 dB of path loss at n = 2, about one sigma) and its exponent is one that
# radio propagation produces indoors; otherwise no link model is written.
LINK_MIN_SPAN = 1.5
LINK_EXPONENT = (1.0, 6.0)


@dataclass(frozen=True)
class CalibrateConfig:
    recording: Path
    out: Path
    robust: bool
    offsets: bool
    max_range: float | None
    truth_max_gap_s: float


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="recording folder with truth.csv")
    parser.add_argument("--out", type=Path, required=True, metavar="MODEL",
                        help="model file to write (JSON)")
    parser.add_argument("--plain", action="store_true",
                        help="ordinary least squares instead of the robust fit")
    parser.add_argument("--no-offsets", action="store_true",
                        help="fit one A for every link (no per-RN / per-MN offsets)")
    parser.add_argument("--max-range", type=float, metavar="M",
                        help="fit only samples within M metres (the paper's 'log 8.1 m' model)")
    parser.add_argument("--truth-max-gap", type=float, default=1.0, metavar="S",
                        help="use a reading only if truth samples lie within S seconds on both "
                             "sides (default 1)")


def run(args: argparse.Namespace) -> int:
    return main(CalibrateConfig(args.recording, args.out, not args.plain, not args.no_offsets,
                                args.max_range, args.truth_max_gap))


def _bic_table(samples: Samples, fit: pathloss.LogFit, n_rn: int, n_mn: int,
               config: CalibrateConfig) -> list[pathloss.ModelScore]:
    s = samples.anchors
    bias = np.zeros_like(s.rss)
    if fit.rx_offsets is not None:
        bias += fit.rx_offsets[s.rn_index]
    if fit.tx_offsets is not None:
        bias += fit.tx_offsets[s.mn_index]
    n_offsets = (n_rn - 1 if fit.rx_offsets is not None else 0) + \
                (n_mn - 1 if fit.tx_offsets is not None else 0)
    # The offsets move to the readings' side: the residuals, hence the scores, are the same.
    scores = pathloss.compare_models(s.distance, s.rss - bias, {"this fit": fit.model},
                                     {"this fit": 3 + n_offsets})
    plain = pathloss.fit_log_distance(s.distance, s.rss, robust=config.robust)
    candidates = {"log, no offsets": plain.model,
                  "paper log": pathloss.PAPER_LOG, "paper IEEE 802.15.4": pathloss.PAPER_IEEE}
    n_params = {"log, no offsets": 3, "paper log": 0, "paper IEEE 802.15.4": 0}
    if np.any(s.distance <= PAPER_RANGE_M) and np.ptp(s.distance[s.distance <= PAPER_RANGE_M]):
        near = pathloss.fit_log_distance(s.distance, s.rss, robust=config.robust,
                                         max_range=PAPER_RANGE_M)
        candidates["log fitted within 8.1 m"] = near.model
        n_params["log fitted within 8.1 m"] = 3
    scores += pathloss.compare_models(s.distance, s.rss, candidates, n_params)
    return sorted(scores, key=lambda score: score.bic)


def main(config: CalibrateConfig) -> int:
    try:
        recording = load_recording(config.recording)
    except RecordingError as exc:
        print(f"cofuse calibrate-offline: {exc}", file=sys.stderr)
        return EXIT_INPUT
    if not recording.truth:
        print(f"cofuse calibrate-offline: {config.recording} has no truth.csv: the distances "
              "of its readings are unknown", file=sys.stderr)
        return EXIT_INPUT
    site = recording.site
    samples = collect(recording, int(config.truth_max_gap_s * 1e9))
    s = samples.anchors
    n_rn, n_mn = len(site.rn_names), len(site.mn_names)
    try:
        fit = pathloss.fit_log_distance(
            s.distance, s.rss, robust=config.robust, max_range=config.max_range,
            rx_index=s.rn_index if config.offsets else None,
            tx_index=s.mn_index if config.offsets else None,
            n_rx=n_rn if config.offsets else None, n_tx=n_mn if config.offsets else None)
    except ValueError as exc:
        print(f"cofuse calibrate-offline: cannot fit {config.recording}: {exc}", file=sys.stderr)
        return EXIT_INPUT

    m = fit.model
    print(f"{config.recording}: {fit.n_samples} anchor readings at known distances "
          f"({s.distance.min():.2f}-{s.distance.max():.2f} m), {samples.without_truth} without "
          f"truth, {samples.not_used} RN-RN or same-formation readings not used")
    print(f"fit ({'robust' if config.robust else 'least squares'}"
          f"{', offsets' if config.offsets else ''}"
          f"{f', d <= {config.max_range} m' if config.max_range else ''}): "
          f"A = {m.A:.3f} dBm, n = {m.n:.4f}, sigma = {m.sigma:.3f} dB")
    if fit.rx_offsets is not None:
        print("  rx offsets (dB): " + ", ".join(f"{name} {v:+.2f}" for name, v
                                                 in zip(site.rn_names, fit.rx_offsets)))
    if fit.tx_offsets is not None:
        print("  tx offsets (dB): " + ", ".join(f"{name} {v:+.2f}" for name, v
                                                 in zip(site.mn_names, fit.tx_offsets)))
    print("model comparison on the same samples (best first, by BIC):")
    print(f"  {'model':<26} {'sigma dB':>9} {'bias dB':>8} {'AIC':>12} {'BIC':>12}")
    for score in _bic_table(samples, fit, n_rn, n_mn, config):
        print(f"  {score.name:<26} {score.residual_sigma:>9.3f} {score.bias:>8.3f} "
              f"{score.aic:>12.1f} {score.bic:>12.1f}")

    link = None
    if samples.links.rss.size > 3 and np.ptp(samples.links.distance) > 0:
        lf = pathloss.fit_log_distance(samples.links.distance, samples.links.rss,
                                       robust=config.robust)
        print(f"links between formations: {lf.n_samples} readings "
              f"({samples.links.distance.min():.2f}-{samples.links.distance.max():.2f} m): "
              f"A = {lf.model.A:.3f} dBm, n = {lf.model.n:.4f}, sigma = {lf.model.sigma:.3f} dB")
        span = samples.links.distance.max() / samples.links.distance.min()
        if span >= LINK_MIN_SPAN and LINK_EXPONENT[0] <= lf.model.n <= LINK_EXPONENT[1]:
            link = LinkModel(A=lf.model.A, n=lf.model.n, sigma=lf.model.sigma,
                             n_samples=lf.n_samples, residual_sigma=lf.residual_sigma)
        else:
            print(f"  not written: it needs distances spanning a factor of {LINK_MIN_SPAN} "
                  f"(these span {span:.2f}) and an exponent within {LINK_EXPONENT}")

    stamp = int(max(s.t_ns.max(), samples.links.t_ns.max(initial=0)))
    try:
        model = ModelFile(
            t_ns=stamp, kind="log", A=m.A, n=m.n, sigma=m.sigma, d0=m.d0,
            max_range=config.max_range,
            rx_offsets=({} if fit.rx_offsets is None else
                        {name: float(v) for name, v in zip(site.rn_names, fit.rx_offsets)}),
            tx_offsets=({} if fit.tx_offsets is None else
                        {name: float(v) for name, v in zip(site.mn_names, fit.tx_offsets)}),
            n_samples=fit.n_samples, residual_sigma=fit.residual_sigma, fitted_at_ns=stamp,
            mn_link=link)
    except ValueError as exc:  # a fit that no fuser would accept (e.g. n <= 0)
        print(f"cofuse calibrate-offline: {config.recording}: the fit is not a usable model: "
              f"{exc}", file=sys.stderr)
        return EXIT_INPUT
    config.out.parent.mkdir(parents=True, exist_ok=True)
    config.out.write_text(format_model(model) + "\n", encoding="utf-8")
    print(f"wrote {config.out}")
    return 0
