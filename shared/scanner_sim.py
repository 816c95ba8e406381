"""A simulated site of independent BLE scanners: each anchor hears one walking tag at its own
rate and on its own clock, as ESPresense nodes or Raspberry Pi dongles do, written as a cofuse
recording in the shape a user would get from such a system.

Each anchor j reports at its own rate f_j (uniform in `rate_hz`) from its own phase; reading k
of anchor j is taken at t = t0 + (phase_j + k)/f_j and stamped with that time plus the anchor's
clock jitter N(0, jitter²). Its RSS is the log-distance model at the true distance at the true
time plus N(0, σ²) shadowing. The tag walks a closed path at constant speed, starting at
`start` — by default in a corner far from the anchor that reports first, so that "start the
track at the first anchor heard" costs metres.

Shapes of the same readings (`write_recording`):

- `async`: rss.csv without beacon_seq, every reading at its own stamped time (the real shape);
- `sequence`: the same rows with a beacon_seq per `round_s` window (what a gateway that batches
  several scanners' reports per round would give: several readings of one link per round);
- `rounds`: the ideal coordinator: readings at their true times (no clock jitter) numbered by
  `round_s` round, the reference that independent clocks are compared against.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording.model_file import format_model
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.site import Formation, MobileNode, ReferenceNode, Site

Shape = Literal["async", "sequence", "rounds"]

ANCHORS = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [20.0, 7.0], [20.0, 14.0],
                    [10.0, 14.0], [0.0, 14.0], [0.0, 7.0]])
"""Eight scanners on the walls of a 20 m × 14 m hall."""
PATH = np.array([[17.0, 11.0], [3.0, 11.0], [3.0, 3.0], [17.0, 3.0]])
"""A loop inside the hall, walked from its first corner."""
MODEL = LogDistance(A=-59.0, n=2.2, sigma=4.0)
"""A BLE tag's typical 1 m power and an open hall's exponent; 4 dB shadowing."""


@dataclass(frozen=True)
class ScannerRun:
    t0_ns: int
    true_t_ns: np.ndarray
    """(R,) when each reading was taken."""
    stamp_t_ns: np.ndarray
    """(R,) the time its scanner stamped on it."""
    anchor: np.ndarray
    """(R,) anchor index."""
    rss_dbm: np.ndarray
    truth_t_ns: np.ndarray
    truth: np.ndarray
    """(T, 2) the tag's true position at truth_t_ns."""


def position(path: np.ndarray, speed: float, t_s: np.ndarray) -> np.ndarray:
    """(…, 2) position on the closed polyline `path` after t_s seconds at `speed`."""
    closed = np.vstack([path, path[:1]])
    legs = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    ends = np.cumsum(legs)
    s = np.mod(np.asarray(t_s) * speed, ends[-1])
    leg = np.searchsorted(ends, s, side="right")
    leg = np.minimum(leg, len(legs) - 1)
    start = ends[leg] - legs[leg]
    frac = (s - start) / legs[leg]
    return closed[leg] + frac[..., None] * (closed[leg + 1] - closed[leg])


def simulate_scanners(seed: int = 0, duration_s: float = 120.0, rate_hz: tuple[float, float] = (1.0, 3.0),
                      jitter_s: float = 0.02, speed: float = 0.8, t0_ns: int = 1_700_000_000 * 10**9,
                      first_far: bool = True) -> ScannerRun:
    """Readings of every anchor over `duration_s`; with `first_far`, the anchor that reports
    first is the one farthest from the start (at least 10 m here)."""
    rng = np.random.default_rng(seed)
    N = len(ANCHORS)
    rates = rng.uniform(*rate_hz, N)
    phases = rng.uniform(0.1, 1.0, N)  # in periods
    if first_far:
        far = int(np.argmax(np.linalg.norm(ANCHORS - PATH[0], axis=1)))
        phases[far] = 0.02
    times, anchors = [], []
    for j in range(N):
        k = np.arange(int(duration_s * rates[j]) + 1)
        t = (phases[j] + k) / rates[j]
        t = t[t < duration_s]
        times.append(t)
        anchors.append(np.full(t.size, j))
    true_t = np.concatenate(times)
    anchor = np.concatenate(anchors)
    order = np.argsort(true_t, kind="stable")
    true_t, anchor = true_t[order], anchor[order]
    where = position(PATH, speed, true_t)
    d = np.linalg.norm(where - ANCHORS[anchor], axis=1)
    rss = MODEL.mean_rss(d) + rng.normal(0.0, MODEL.sigma, d.size)
    rss = np.clip(rss, -119.0, -1.0)
    stamp = true_t + rng.normal(0.0, jitter_s, true_t.size)
    truth_t = np.arange(0.0, duration_s, 0.1)
    return ScannerRun(t0_ns, t0_ns + np.round(true_t * 1e9).astype(np.int64),
                      t0_ns + np.round(stamp * 1e9).astype(np.int64), anchor, rss,
                      t0_ns + np.round(truth_t * 1e9).astype(np.int64),
                      position(PATH, speed, truth_t))


def site() -> Site:
    return Site(site="scanner-hall", dim=2,
                reference_nodes=[ReferenceNode(name=f"scanner{j + 1}", position=list(p))
                                 for j, p in enumerate(ANCHORS.tolist())],
                mobile_nodes=[MobileNode(name="tag")],
                formations=[Formation(name="walker", nodes=["tag"], body_offsets=[[0.0, 0.0]])],
                outline=[[-0.5, -0.5], [20.5, -0.5], [20.5, 14.5], [-0.5, 14.5]],
                source="cofuse simulate-scanners (shared/scanner_sim.py)")


def model_message(t_ns: int) -> PathLossModelMsg:
    return PathLossModelMsg(t_ns=t_ns, kind="log", A=MODEL.A, n=MODEL.n, sigma=MODEL.sigma,
                            n_samples=0, residual_sigma=MODEL.sigma, fitted_at_ns=t_ns)


def write_recording(run: ScannerRun, path: str | Path, shape: Shape = "async",
                    round_s: float = 0.5) -> Path:
    """The run as a recording folder of the given shape, with the true model as model.json."""
    path = Path(path)
    t = run.true_t_ns if shape == "rounds" else run.stamp_t_ns
    order = np.argsort(t, kind="stable")
    round_ns = round(round_s * 1e9)
    names = [f"scanner{j + 1}" for j in range(len(ANCHORS))]
    with RecordingWriter(path, site(), beacon_seq=shape != "async") as writer:
        for k in order.tolist():
            seq = None if shape == "async" else int((t[k] - run.t0_ns) // round_ns) % 65536
            writer.write_rss(int(t[k]), names[run.anchor[k]], "tag", float(run.rss_dbm[k]), seq)
        for tt, p in zip(run.truth_t_ns.tolist(), run.truth.tolist()):
            writer.write_truth(tt, "walker", p)
    (path / "model.json").write_text(format_model(model_message(run.t0_ns)) + "\n",
                                     encoding="utf-8")
    return path
