"""What `cofuse viz` draws: decoded cofuse messages turned into Rerun entities, and the layout.

No transport here: the service's loop hands each decoded message to `SceneLogger`, which logs it
at the message's own time (`t_ns` on the timeline "time"), never the wall clock, so a recording
replays the run as it happened. Entities:

  world/reference_nodes            the RNs of the site file (static points with their names)
  world/{formation}/estimate       each node's estimated position (points with node names)
  world/{formation}/covariance     the host's position uncertainty: the `confidence` ellipse
                                   (2-D, a closed line) or ellipsoid (3-D)
  world/{formation}/trail          the host's estimated path over the last `trail` seconds
  world/{formation}/truth          each node's true position, where a simulator publishes it
  world/{formation}/truth_trail    the host's true path over the same span
  error/{formation}                host-position error against the truth (metres)
  rss/{formation}/{node}           RSS of that node's beacon at each RN (one series per RN, dBm)
  calibration/model                the current path-loss model (text)

Cost: an `rr.log` call costs 25-110 µs, so the geometry of one message is one call per entity,
and the time series (RSS: N readings per beacon per node; the error) are buffered as columns and
sent with `send_columns` every `flush_period` seconds of message time.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from cofuse.services.viz.accuracy import NS, TruthHistory, position_error
from cofuse.shared.messages import Estimate, GroundTruth, PathLossModelMsg, RssBatch
from cofuse.shared.site import Site
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

TIMELINE = "time"
ELLIPSE_VERTICES = 64
RN_COLOR = (150, 150, 150)
# One colour per formation (cycled); the truth of a formation is drawn in a lighter shade.
PALETTE = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
           (23, 190, 207), (227, 119, 194), (188, 189, 34)]


def _lighter(color: tuple[int, int, int]) -> tuple[int, int, int]:
    return tuple(int(c + (255 - c) * 0.55) for c in color)


def set_message_time(recording: rr.RecordingStream, t_ns: int) -> None:
    recording.set_time(TIMELINE, timestamp=np.datetime64(int(t_ns), "ns"))


WIDE_SITE = 2.5
"""A 2-D site whose reference nodes span this many times more in x than in y (a corridor) is
drawn above the plots rather than beside them, so it gets the screen's width."""


def blueprint(site: Site) -> rrb.Blueprint:
    """The viewer layout: the site, beside (or, for a corridor, above) the error plot and the
    per-formation RSS plots."""
    view = rrb.Spatial2DView if site.dim == 2 else rrb.Spatial3DView
    spatial = view(origin="/world", name=f"site {site.site}")
    error = rrb.TimeSeriesView(origin="/error", name="host position error (m)")
    rss = [rrb.TimeSeriesView(origin=f"/rss/{f.name}", name=f"RSS {f.name} (dBm)")
           for f in site.formations]
    rss_view = rrb.Tabs(*rss) if len(rss) > 1 else rss[0]
    span = np.ptp(np.array([rn.position for rn in site.reference_nodes]), axis=0)
    if site.dim == 2 and span[0] > WIDE_SITE * max(span[1], 1e-9):
        layout = rrb.Vertical(spatial, rrb.Horizontal(error, rss_view), row_shares=[1, 1])
    else:
        layout = rrb.Horizontal(spatial, rrb.Vertical(error, rss_view), column_shares=[3, 2])
    return rrb.Blueprint(layout,
                         rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))


def covariance_ellipse(center: np.ndarray, covariance: np.ndarray, scale: float) -> np.ndarray:
    """(ELLIPSE_VERTICES + 1, 2) closed outline of {x : (x−c)ᵀ P⁻¹ (x−c) = scale²}."""
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    axes = eigenvectors * (scale * np.sqrt(np.clip(eigenvalues, 0.0, None)))
    angle = np.linspace(0.0, 2.0 * np.pi, ELLIPSE_VERTICES + 1)
    return center + np.stack([np.cos(angle), np.sin(angle)], axis=1) @ axes.T


def covariance_ellipsoid(covariance: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(half sizes (3,), quaternion xyzw (4,)) of the ellipsoid of a 3×3 covariance."""
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    if np.linalg.det(eigenvectors) < 0:
        eigenvectors[:, 2] = -eigenvectors[:, 2]  # a rotation, not a reflection
    half_sizes = scale * np.sqrt(np.clip(eigenvalues, 0.0, None))
    return half_sizes, Rotation.from_matrix(eigenvectors).as_quat()


class _Columns:
    """Rows of one scalar entity (each row `width` values) waiting for `send_columns`."""

    def __init__(self, width: int) -> None:
        self.width = width
        self.times: list[int] = []
        self.values: list[np.ndarray] = []

    def add(self, t_ns: int, values: np.ndarray) -> None:
        self.times.append(t_ns)
        self.values.append(values)

    def send(self, recording: rr.RecordingStream, entity: str) -> None:
        if not self.times:
            return
        recording.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, timestamp=np.array(self.times, dtype="datetime64[ns]"))],
            columns=rr.Scalars.columns(scalars=np.concatenate(self.values)).partition(
                [self.width] * len(self.times)))
        self.times.clear()
        self.values.clear()


@dataclass
class _FormationScene:
    color: tuple[int, int, int]
    trail: deque = field(default_factory=deque)  # (t_ns, host position)
    truth_trail: deque = field(default_factory=deque)
    truth: TruthHistory = field(default_factory=TruthHistory)


class SceneError(ValueError):
    """A message that does not fit the site: `reason` is the Health counter it is dropped under
    ("unknown": a formation, node or RN the site file does not have; "wrong_dimension")."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class SceneLogger:
    """Logs a site's messages to one Rerun recording. A message that does not fit the site
    raises SceneError before anything of it is logged (the caller counts and drops it)."""

    def __init__(self, recording: rr.RecordingStream, site: Site, *, trail_s: float = 10.0,
                 confidence: float = 0.95, flush_period_s: float = 0.5) -> None:
        self.recording = recording
        self.site = site
        self.dim = site.dim
        self.trail_ns = round(trail_s * NS)
        self.scale = float(np.sqrt(chi2.ppf(confidence, site.dim)))
        self.confidence = confidence
        self.flush_period_ns = round(flush_period_s * NS)
        self.rn_names = [rn.name for rn in site.reference_nodes]
        self._rn_index = {name: j for j, name in enumerate(self.rn_names)}
        self._formations = {f.name: _FormationScene(PALETTE[i % len(PALETTE)])
                            for i, f in enumerate(site.formations)}
        self._nodes = {f.name: set(f.nodes) for f in site.formations}
        self._columns: dict[str, _Columns] = {}
        self._last_flush_ns: int | None = None
        self._points = rr.Points2D if self.dim == 2 else rr.Points3D
        self._strips = rr.LineStrips2D if self.dim == 2 else rr.LineStrips3D

    def log_static(self) -> None:
        """What never changes, once: the reference nodes, and the styling (colours, sizes, labels)
        of every formation's entities and series, so each message logs its geometry alone."""
        log = self.recording.log
        log("world/reference_nodes",
            self._points([rn.position for rn in self.site.reference_nodes], labels=self.rn_names,
                         colors=RN_COLOR, radii=0.12), static=True)
        points, strips = self._points.from_fields, self._strips.from_fields
        for formation in self.site.formations:
            name = formation.name
            color = self._formations[name].color
            light = _lighter(color)
            log(f"world/{name}/estimate", points(labels=formation.nodes, colors=color, radii=0.1),
                static=True)
            log(f"world/{name}/trail", strips(colors=color, radii=0.03), static=True)
            log(f"world/{name}/truth", points(colors=light, radii=0.06), static=True)
            log(f"world/{name}/truth_trail", strips(colors=light, radii=0.015), static=True)
            log(f"world/{name}/covariance",
                strips(colors=color, radii=0.02) if self.dim == 2 else
                rr.Ellipsoids3D.from_fields(colors=color, fill_mode="MajorWireframe"), static=True)
            log(f"error/{name}", rr.SeriesLines(names=name, colors=color), static=True)
            for node in formation.nodes:
                log(f"rss/{name}/{node}",
                    rr.SeriesLines(names=[f"{node}→{rn}" for rn in self.rn_names]), static=True)

    def estimate(self, estimate: Estimate) -> float | None:
        """Log one estimate; its host-position error against the truth, if there is truth."""
        scene = self._formation(estimate.formation, estimate.position)
        name = estimate.formation
        t_ns = estimate.t_ns
        position = np.asarray(estimate.position)
        covariance = np.asarray(estimate.covariance).reshape(estimate.covariance_dim, -1)
        position_covariance = covariance[: self.dim, : self.dim]
        set_message_time(self.recording, t_ns)
        log = self.recording.log
        log(f"world/{name}/estimate", self._points.from_fields(positions=estimate.node_position))
        if self.dim == 2:
            outline = covariance_ellipse(position, position_covariance, self.scale)
            log(f"world/{name}/covariance", rr.LineStrips2D.from_fields(strips=[outline]))
        else:
            half_sizes, quaternion = covariance_ellipsoid(position_covariance, self.scale)
            log(f"world/{name}/covariance",
                rr.Ellipsoids3D.from_fields(centers=[position], half_sizes=[half_sizes],
                                            quaternions=[rr.Quaternion(xyzw=quaternion)]))
        log(f"world/{name}/trail",
            self._strips.from_fields(strips=[self._extend(scene.trail, t_ns, position)]))
        error = position_error(estimate, scene.truth)
        if error is not None:
            self._column(f"error/{name}", 1).add(t_ns, np.array([error]))
        self._maybe_flush(t_ns)
        return error

    def truth(self, truth: GroundTruth) -> None:
        scene = self._formation(truth.formation, truth.position)
        scene.truth.add(truth)
        set_message_time(self.recording, truth.t_ns)
        log = self.recording.log
        log(f"world/{truth.formation}/truth",
            self._points.from_fields(positions=truth.node_position))
        trail = self._extend(scene.truth_trail, truth.t_ns, np.asarray(truth.position))
        log(f"world/{truth.formation}/truth_trail", self._strips.from_fields(strips=[trail]))

    def rss(self, batch: RssBatch) -> None:
        """Buffer one beacon's readings as a row of N values (NaN where an RN did not hear it)."""
        if batch.node not in self._nodes.get(batch.formation, ()):
            raise SceneError("unknown", f"node {batch.node!r} of formation {batch.formation!r} "
                                        "is not in the site file")
        row = np.full(len(self.rn_names), np.nan)
        for rn, value in zip(batch.rn, batch.rss_dbm):
            if rn not in self._rn_index:
                raise SceneError("unknown", f"reference node {rn!r} is not in the site file")
            row[self._rn_index[rn]] = value
        self._column(f"rss/{batch.formation}/{batch.node}", len(row)).add(batch.t_ns, row)
        self._maybe_flush(batch.t_ns)

    def model(self, model: PathLossModelMsg) -> None:
        set_message_time(self.recording, model.t_ns)
        offsets = ", ".join(f"{name} {value:+.2f}" for name, value in sorted(model.rx_offsets.items()))
        text = (f"**{model.kind}** path-loss model: A = {model.A:.2f} dBm, n = {model.n:.3f}, "
                f"σ = {model.sigma:.2f} dB, d0 = {model.d0:g} m\n\n"
                f"{model.n_samples} samples, residual σ = {model.residual_sigma:.2f} dB\n\n"
                f"receive offsets (dB): {offsets or 'none'}")
        self.recording.log("calibration/model", rr.TextDocument(text, media_type="text/markdown"))

    def flush(self) -> None:
        """Send every buffered time series now."""
        for entity, columns in self._columns.items():
            columns.send(self.recording, entity)

    def _formation(self, name: str, position: list[float]) -> _FormationScene:
        scene = self._formations.get(name)
        if scene is None:
            raise SceneError("unknown", f"formation {name!r} is not in the site file")
        if len(position) != self.dim:
            raise SceneError("wrong_dimension", f"a {len(position)}-D position of {name!r} in a "
                                                f"{self.dim}-D site")
        return scene

    def _column(self, entity: str, width: int) -> _Columns:
        columns = self._columns.get(entity)
        if columns is None:
            columns = self._columns[entity] = _Columns(width)
        return columns

    def _maybe_flush(self, t_ns: int) -> None:
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        elif t_ns - self._last_flush_ns >= self.flush_period_ns:
            self.flush()
            self._last_flush_ns = t_ns

    def _extend(self, trail: deque, t_ns: int, position: np.ndarray) -> np.ndarray:
        """Append to a trail, forget what is older than the trail span, return its points."""
        trail.append((t_ns, position))
        while trail and trail[0][0] < t_ns - self.trail_ns:
            trail.popleft()
        return np.array([p for _, p in trail])
