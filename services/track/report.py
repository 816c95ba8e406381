"""Accuracy of a tracked recording against its ground truth, next to two per-epoch baselines on
the same readings, and the report's outputs (table, CSV, JSON, plot, Rerun recording).

Error = Euclidean distance between the estimated and the true host position (the paper's
Eq. 33-34), in the site's dimensions or, with `horizontal`, in x, y only (a 3D filter judged
against a floor-plan truth), at each epoch whose time lies within the truth samples
(interpolated linearly, no further than `max_gap` from a truth sample on each side). The tracker
is scored on every epoch with truth and an estimate; the baselines, which fix a position from one
epoch alone, only on those of them with at least three distinct anchors (MIN_ANCHORS: fewer do
not determine a position), and the tracker again on just those epochs, so the comparison is on
equal footing. How many epochs the baselines skipped is reported.

What users of trackers complain about most — positions that jump or get stuck — is measured per
formation (`Behaviour`): the largest step between consecutive estimates, the time from each
track start until the error first falls to 2 m or less, and the longest stretch with the error
above 2 m.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from cofuse.services.track.offline import OfflineRun, floor_outline
from cofuse.shared import baselines, geometry
from cofuse.shared.recording.reader import Recording
from cofuse.shared.tracking.pipeline import DROPS
from cofuse.shared.tracking.start import MIN_ANCHORS

METHODS = ("tracker", "nls", "centroid")
ERRORS = ("auto", "full", "horizontal")
"""What `--error` can score: see horizontal_error."""
LABELS = {"tracker": "cofuse EKF", "nls": "NLS multilateration", "centroid": "weighted centroid",
          "tracker_anchored": "cofuse EKF, ≥3 anchors"}
OVER_M = 2.0


@dataclass(frozen=True)
class ErrorStats:
    epochs: int
    mean: float
    rmse: float
    p50: float
    p90: float
    p95: float
    over_2m: float

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        if errors.size == 0:
            return cls(0, *(math.nan,) * 6)
        p50, p90, p95 = np.percentile(errors, [50, 90, 95])
        return cls(int(errors.size), float(errors.mean()), float(np.sqrt(np.mean(errors ** 2))),
                   float(p50), float(p90), float(p95), float(np.mean(errors > OVER_M)))


@dataclass(frozen=True)
class FormationScore:
    name: str
    t_ns: np.ndarray
    """(E,) epoch times."""
    truth: np.ndarray
    """(E, D) true host positions (NaN without truth)."""
    positions: dict[str, np.ndarray]
    """method -> (E, D) host positions (NaN where the method gave none)."""
    scored: np.ndarray
    """(E,) bool: epochs with truth and a tracker estimate (the tracker's statistics)."""
    anchored: np.ndarray
    """(E,) bool: the scored epochs with at least MIN_ANCHORS anchors (the baselines')."""
    errors: dict[str, np.ndarray]
    """method -> (E,) errors (NaN where not scored)."""
    stats: dict[str, ErrorStats]
    """tracker on `scored`; nls, centroid and tracker_anchored on `anchored`."""
    behaviour: Behaviour

    @property
    def skipped(self) -> int:
        """Scored epochs the baselines skipped (fewer than MIN_ANCHORS anchors)."""
        return int(np.count_nonzero(self.scored & ~self.anchored))


@dataclass(frozen=True)
class Behaviour:
    """Jumps and sticking of one formation's track."""

    starts: int
    """Estimates that began a track (the first and every restart or re-initialisation)."""
    max_step_m: float
    """Largest distance between consecutive estimates of one track."""
    converge_s: float
    """Longest time, over the track starts with truth, from a start until the error first
    fell to OVER_M or less (NaN without truth; inf when it never did)."""
    longest_over_2m_s: float
    """Longest stretch of scored epochs with the error above OVER_M."""


def score(recording: Recording, run: OfflineRun, max_gap_ns: int, horizontal: bool = False,
          baselines_too: bool = True) -> dict[str, FormationScore]:
    """Baselines on the readings of every epoch with enough anchors, and the errors of all
    three methods; without `baselines_too`, the tracker's only (the baselines' positions and
    figures are NaN: `cofuse tune` scores dozens of settings, and the bounded least-squares fit
    of every epoch costs more than tracking it)."""
    site = recording.site
    D = site.dim
    outline = floor_outline(recording)
    scores = {}
    for name, formation in run.formations.items():
        body = site.body_offsets(name)
        E = len(formation.epochs)
        t = np.array([e.t_ns for e in formation.epochs], dtype=np.int64)
        positions = {m: np.full((E, D), np.nan) for m in METHODS}
        anchors = np.array([e.anchors for e in formation.epochs], dtype=np.int64)
        for k, (epoch, estimate, measurement) in enumerate(
                zip(formation.epochs, formation.estimates, formation.measurements)):
            if estimate is not None:
                positions["tracker"][k] = estimate.position
            if anchors[k] < MIN_ANCHORS or not baselines_too:
                continue
            offsets = geometry.world_offsets(body, epoch.carrier_attitude)
            heights = getattr(measurement, "height_delta", None)
            positions["nls"][k] = baselines.multilaterate(
                epoch.z, site.rn_positions, offsets, measurement.path_loss, measurement.bias,
                heights, outline)
            positions["centroid"][k] = baselines.weighted_centroid(
                epoch.z, site.rn_positions, offsets, measurement.bias, outline=outline)
        truth = _truth(recording, name, t, max_gap_ns)
        scored = np.isfinite(truth).all(axis=1) & np.isfinite(positions["tracker"]).all(axis=1)
        anchored = scored & (anchors >= MIN_ANCHORS)
        errors = {}
        axes = slice(0, 2) if horizontal else slice(0, D)
        for method, p in positions.items():
            e = np.linalg.norm(p[:, axes] - truth[:, axes], axis=1)
            e[~(anchored if method != "tracker" else scored)] = np.nan
            errors[method] = e
        stats = {"tracker": ErrorStats.of(errors["tracker"][scored]),
                 "tracker_anchored": ErrorStats.of(errors["tracker"][anchored])}
        stats |= {m: ErrorStats.of(errors[m][anchored]) for m in METHODS[1:]}
        behaviour = _behaviour(formation, t, errors["tracker"], scored)
        scores[name] = FormationScore(name, t, truth, positions, scored, anchored, errors, stats,
                                      behaviour)
    return scores


def horizontal_error(recording: Recording, error: str) -> bool:
    """Whether `error` (one of ERRORS) scores x, y only on this recording. `auto` scores what
    the truth can tell: x, y only when it carries no real height — a 3D site whose truth z is
    the same everywhere (a tag on a robot's mast, a floor plan's points at one height), so the
    error of a free height would be counted against a height nobody measured — and every
    dimension otherwise (a 2D site has no other)."""
    if error != "auto":
        return error == "horizontal"
    if recording.site.dim == 2:
        return False
    heights = np.concatenate([track.values[:, 2] for track in recording.truth.values()]
                             or [np.zeros(0)])
    heights = heights[np.isfinite(heights)]
    return heights.size > 0 and bool(np.all(heights == heights[0]))


def _behaviour(formation, t: np.ndarray, error: np.ndarray, scored: np.ndarray) -> Behaviour:
    estimates = [(k, e) for k, e in enumerate(formation.estimates) if e is not None]
    starts = [k for k, e in estimates if e.start]
    steps = [float(np.linalg.norm(b.position - a.position))
             for (_, a), (_, b) in zip(estimates, estimates[1:]) if not b.start]
    converge = []
    for k in starts:
        later = np.flatnonzero(scored[k:])
        if later.size == 0:
            continue
        within = later[error[k:][later] <= OVER_M]
        converge.append((t[k + within[0]] - t[k]) * 1e-9 if within.size else math.inf)
    longest = 0.0
    run_start = None
    for k in np.flatnonzero(scored):
        if error[k] > OVER_M:
            run_start = t[k] if run_start is None else run_start
            longest = max(longest, (t[k] - run_start) * 1e-9)
        else:
            run_start = None
    return Behaviour(len(starts), max(steps, default=0.0),
                     max(converge) if converge else math.nan, longest)


def format_behaviour(b: Behaviour) -> str:
    return (f"  track: {b.starts} start(s), largest step {b.max_step_m:.2f} m, within "
            f"{OVER_M:g} m {b.converge_s:.1f} s after a start (worst), longest stretch over "
            f"{OVER_M:g} m {b.longest_over_2m_s:.1f} s")


def format_counts(counts: dict[str, int]) -> str:
    """Readings taken, combined and dropped by reason (DROPS): nothing is dropped silently."""
    drops = {reason: counts[reason] for reason in DROPS if counts.get(reason)}
    dropped = ", ".join(f"{reason} {n}" for reason, n in drops.items()) or "none"
    return (f"  readings: {counts['readings']} grouped ({counts['readings_combined']} combined "
            f"with another of the same link), {counts['pooled_epochs']} epochs pooled for a "
            f"start; dropped: {dropped}")


def _truth(recording: Recording, formation: str, t: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """True host position at times t: the formation's truth, else its host node's."""
    host = recording.site.formation_by_name[formation].nodes[0]
    track = recording.truth.get(formation) or recording.truth.get(host)
    if track is None:
        return np.full((len(t), recording.site.dim), np.nan)
    return track.at(t, max_gap_ns)


def pooled(scores: dict[str, FormationScore]) -> dict[str, ErrorStats]:
    """Statistics over the scored epochs of every formation together."""
    out = {"tracker": ErrorStats.of(np.concatenate([s.errors["tracker"][s.scored]
                                                    for s in scores.values()])),
           "tracker_anchored": ErrorStats.of(np.concatenate([s.errors["tracker"][s.anchored]
                                                             for s in scores.values()]))}
    return out | {m: ErrorStats.of(np.concatenate([s.errors[m][s.anchored]
                                                   for s in scores.values()]))
                  for m in METHODS[1:]}


def format_table(title: str, stats: dict[str, ErrorStats], skipped: int = 0) -> str:
    """The accuracy table; with `skipped` epochs the baselines could not fix (fewer than three
    anchors), a row of the tracker on the baselines' epochs too."""
    lines = [title,
             f"  {'method':<22} {'epochs':>6} {'mean':>7} {'rmse':>7} {'p50':>7} {'p90':>7} "
             f"{'p95':>7} {'>2 m':>6}"]
    rows = ("tracker", "tracker_anchored", "nls", "centroid") if skipped else METHODS
    for method in rows:
        s = stats[method]
        lines.append(f"  {LABELS[method]:<22} {s.epochs:>6} {s.mean:>7.3f} {s.rmse:>7.3f} "
                     f"{s.p50:>7.3f} {s.p90:>7.3f} {s.p95:>7.3f} {s.over_2m:>6.1%}")
    if skipped:
        lines.append(f"  baselines on the {stats['nls'].epochs} epochs with ≥ {MIN_ANCHORS} "
                     f"anchors ({skipped} skipped)")
    return "\n".join(lines)


def report_dict(scores: dict[str, FormationScore], run: OfflineRun, settings: dict) -> dict:
    """The --json object: pooled figures at the top (the keys issue 5 names), then per formation."""
    overall = pooled(scores)
    t = overall["tracker"]
    out = {
        "epochs": t.epochs, "mean_error_m": t.mean, "rmse_m": t.rmse, "p50_m": t.p50,
        "p90_m": t.p90, "p95_m": t.p95, "over_2m_fraction": t.over_2m,
    }
    for method in ("nls", "centroid"):
        s = overall[method]
        out |= {f"{method}_mean_error_m": s.mean, f"{method}_rmse_m": s.rmse,
                f"{method}_p50_m": s.p50, f"{method}_p90_m": s.p90, f"{method}_p95_m": s.p95,
                f"{method}_over_2m_fraction": s.over_2m}
    out["tracking_cpu_s"] = run.cpu_s
    out["links_fused"] = run.links_fused
    out["links_rejected"] = run.links_rejected
    out["settings"] = settings
    out["baseline_epochs_skipped"] = sum(s.skipped for s in scores.values())
    out["formations"] = {
        name: {method: asdict(stats) for method, stats in s.stats.items()}
        | {"behaviour": asdict(s.behaviour), "baseline_epochs_skipped": s.skipped,
           "counts": run.formations[name].counts}
        for name, s in scores.items()}
    return out


def write_json(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n", encoding="utf-8")


def write_estimates(path: Path, recording: Recording, run: OfflineRun,
                    scores: dict[str, FormationScore]) -> None:
    """One row per fused epoch: t_ns, formation, x, y, z (empty in a 2D site: it does not
    track height, and a node's fixed mounting height is not a measured one), velocity, position
    standard deviations, readings used and rejected, NIS, and the error against the truth (empty
    where unscored)."""
    site = recording.site
    D = site.dim
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, formation in run.formations.items():
        s = scores[name]
        for k, estimate in enumerate(formation.estimates):
            if estimate is None:
                continue
            position = list(estimate.position) + [None] * (3 - D)
            velocity = list(estimate.velocity) + [None] * (3 - D)
            std = list(np.sqrt(np.diag(estimate.covariance)[:D])) + [None] * (3 - D)
            error = s.errors["tracker"][k]
            rows.append((estimate.t_ns, name, *position, *velocity, *std, estimate.used,
                         estimate.rejected, estimate.nis, error if np.isfinite(error) else None))
    rows.sort(key=lambda r: r[0])
    with path.open("w", encoding="utf-8", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(["t_ns", "formation", "x", "y", "z", "vx", "vy", "vz", "std_x", "std_y",
                         "std_z", "readings_used", "readings_rejected", "nis", "error_m"])
        for row in rows:
            writer.writerow(["" if v is None else repr(float(v)) if isinstance(v, float | np.floating)
                             else v for v in row])


def write_plot(path: Path, title: str, scores: dict[str, FormationScore]) -> None:
    """The error CDF of all three methods and the tracker's error over time, per formation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"tracker": ("C0", "-"), "nls": ("C3", "--"), "centroid": ("C2", ":")}
    fig, (cdf, series) = plt.subplots(1, 2, figsize=(11, 4.2))
    for s in scores.values():
        prefix = f"{s.name}: " if len(scores) > 1 else ""
        for method in METHODS:
            e = np.sort(s.errors[method][s.scored])
            if e.size == 0:
                continue
            color, line = styles[method]
            cdf.plot(e, np.arange(1, e.size + 1) / e.size, color=color, linestyle=line,
                     label=f"{prefix}{LABELS[method]} (mean {e.mean():.2f} m)")
        t = (s.t_ns - s.t_ns[0]) * 1e-9
        series.plot(t[s.scored], s.errors["tracker"][s.scored], lw=0.8,
                    label=f"{prefix}{LABELS['tracker']}")
        series.plot(t[s.scored], s.errors["nls"][s.scored], lw=0.5, alpha=0.5, color="C3",
                    label=f"{prefix}{LABELS['nls']}")
    cdf.set(xlabel="host position error (m)", ylabel="fraction of epochs", title="error CDF",
            ylim=(0, 1))
    cdf.grid(alpha=0.3)
    cdf.legend(fontsize=7, loc="lower right")
    series.set(xlabel="time since first epoch (s)", ylabel="error (m)", title="error over time")
    series.grid(alpha=0.3)
    series.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=72)
    plt.close(fig)


def write_rerun(path: Path, recording: Recording, scores: dict[str, FormationScore]) -> None:
    """An .rrd: anchors, and per formation the estimated, true and baseline host positions and
    the error series, on a `time` timeline taken from the epochs' timestamps."""
    import rerun as rr
    import rerun.blueprint as rrb

    site = recording.site
    D = site.dim
    points = rr.Points2D if D == 2 else rr.Points3D
    stream = rr.RecordingStream("cofuse_track")
    blueprint = rrb.Blueprint(rrb.Horizontal(
        (rrb.Spatial2DView if D == 2 else rrb.Spatial3DView)(origin="world", name="site"),
        rrb.TimeSeriesView(origin="error", name="error (m)")))
    stream.save(path, default_blueprint=blueprint)
    stream.log("world/anchors", points(site.rn_positions, labels=list(site.rn_names),
                                       radii=0.08, colors=[200, 200, 200]), static=True)
    colors = {"tracker": [40, 120, 255], "nls": [230, 60, 60], "centroid": [60, 180, 90],
              "truth": [250, 200, 0]}
    for s in scores.values():
        tracks = dict(s.positions) | {"truth": s.truth}
        for label, p in tracks.items():
            keep = np.isfinite(p).all(axis=1)
            if not keep.any():
                continue
            column_time = rr.TimeColumn("time", timestamp=s.t_ns[keep].astype("datetime64[ns]"))
            stream.send_columns(f"world/{s.name}/{label}", indexes=[column_time],
                                columns=points.columns(positions=p[keep]).partition(
                                    np.ones(int(keep.sum()), dtype=int)))
            stream.log(f"world/{s.name}/{label}", points.from_fields(
                colors=[colors[label]], radii=[0.12]), static=True)
        for method in METHODS:
            e = s.errors[method]
            keep = np.isfinite(e)
            if keep.any():
                column_time = rr.TimeColumn("time",
                                            timestamp=s.t_ns[keep].astype("datetime64[ns]"))
                stream.send_columns(f"error/{s.name}/{method}", indexes=[column_time],
                                    columns=rr.Scalars.columns(scalars=e[keep]))
    stream.flush()
    stream.disconnect()
