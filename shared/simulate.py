"""Simulated RSS for a scenario: the truth trajectory, the formation's nodes, and noisy readings.

`simulate` draws R independent runs of the same truth trajectory (the paper's Monte Carlo set-up):
the motion and attitude are deterministic, the readings differ per run. Each reading is the truth
model's mean RSS at the true node–RN distance plus Gaussian noise of the model's σ; a fraction of
readings can be made non-line-of-sight, attenuated by an extra N(μ, s²) dB (a wall or a body in the
way; default N(8, 5²) after SPEC §1's "5–15 dB low").

The Gaussian noise is drawn before the NLOS mixture, so two simulations from equal generators that
differ only in the NLOS fraction share their Gaussian noise (a clean reference that is a fair twin).
Readings of node i occupy columns i·N … i·N + N − 1, so the first m nodes of an M-node simulation
are exactly an m-node simulation (`Simulation.first_nodes`): studies over M share the host's noise.

`calibration_fit` reproduces how the paper got its "fitted" and "Log model (8.1 m)" filter models:
a log-distance fit to calibration readings at known distances, here drawn from the truth model.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from cofuse.shared.geometry import node_positions, world_offsets
from cofuse.shared.pathloss import LogDistance, PathLossModel, fit_log_distance
from cofuse.shared.scenarios import Scenario

DEFAULT_NLOS_MEAN_DB = 8.0
DEFAULT_NLOS_STD_DB = 5.0

# The paper measured RSS "within eighteen meters" to fit its models; calibration draws distances
# uniformly over this range. 0.5 m is about the closest a node is ever put to an RN while surveying.
CALIBRATION_RANGE_M = (0.5, 18.0)
CALIBRATION_SAMPLES = 1000


@dataclass(frozen=True)
class Simulation:
    """R runs of one scenario with M nodes; shapes use T samples, N RNs, S = 2·D."""

    scenario: Scenario
    truth: PathLossModel
    period: float
    t: np.ndarray  # (T,) seconds
    truth_states: np.ndarray  # (T, S) host [position, velocity]
    attitude: np.ndarray  # (T, 3) [roll, pitch, yaw] rad
    offsets_world: np.ndarray  # (T, M, D) world-frame offsets of the nodes from the host
    node_positions: np.ndarray  # (T, M, D)
    rss: np.ndarray  # (R, T, M·N) dBm, NaN = no reading
    nlos_mask: np.ndarray  # (R, T, M·N) bool, True where the reading was attenuated

    @property
    def runs(self) -> int:
        return self.rss.shape[0]

    @property
    def nodes(self) -> int:
        return self.offsets_world.shape[1]

    @property
    def host_positions(self) -> np.ndarray:
        return self.truth_states[:, : self.scenario.D]

    @property
    def time_steps(self) -> np.ndarray:
        """(T,) time since the previous sample; 0 for the first."""
        return np.diff(self.t, prepend=self.t[0])

    def first_nodes(self, m: int) -> Simulation:
        """The same runs seen by the first ``m`` nodes only (node 1 is the host)."""
        if not 1 <= m <= self.nodes:
            raise ValueError(f"cannot take {m} of {self.nodes} nodes")
        columns = m * len(self.scenario.rn_positions)
        return replace(self, offsets_world=self.offsets_world[:, :m], node_positions=self.node_positions[:, :m],
                       rss=self.rss[..., :columns], nlos_mask=self.nlos_mask[..., :columns])


def simulate(scenario: Scenario, *, truth: PathLossModel, period: float, runs: int,
             rng: np.random.Generator, nodes: int, nlos_fraction: float = 0.0,
             nlos_mean: float = DEFAULT_NLOS_MEAN_DB, nlos_std: float = DEFAULT_NLOS_STD_DB,
             duration: float | None = None, height_delta: np.ndarray | None = None) -> Simulation:
    """Simulate ``runs`` runs of ``scenario`` with its first ``nodes`` nodes.

    ``duration`` (seconds) cuts the walk short; by default the host walks the whole path.
    ``height_delta`` (nodes, N): each node's height minus each RN's, for a 2D site whose nodes
    sit at known heights (the RSS is then that of the slant range); None: planar distances.
    """
    if not 1 <= nodes <= scenario.max_nodes:
        raise ValueError(f"scenario {scenario.name!r} has {scenario.max_nodes} nodes; cannot simulate {nodes}")
    if runs < 1:
        raise ValueError(f"runs must be at least 1, not {runs}")
    if not 0.0 <= nlos_fraction <= 1.0:
        raise ValueError(f"nlos_fraction must lie in [0, 1], not {nlos_fraction}")
    if nlos_std < 0:
        raise ValueError(f"nlos_std must not be negative, not {nlos_std}")
    trajectory = scenario.trajectory(period, duration)
    offsets = world_offsets(scenario.body_offsets[:nodes], trajectory.attitude)
    positions = node_positions(trajectory.position, offsets)
    # (T, M, N) true distances, flattened node-major to the stacked index k = i·N + j.
    distance = np.linalg.norm(positions[:, :, None, :] - scenario.rn_positions[None, None], axis=-1)
    if height_delta is not None:
        height_delta = np.asarray(height_delta, dtype=float)
        if height_delta.shape != distance.shape[1:]:
            raise ValueError(f"height_delta must be {distance.shape[1:]}, not {height_delta.shape}")
        distance = np.sqrt(distance ** 2 + height_delta ** 2)
    mean = truth.mean_rss(distance).reshape(len(trajectory.t), -1)
    noise = rng.normal(0.0, truth.sigma, size=(runs, *mean.shape))
    nlos_mask = rng.random(noise.shape) < nlos_fraction
    attenuation = np.where(nlos_mask, rng.normal(nlos_mean, nlos_std, size=noise.shape), 0.0)
    rss = mean[None] + noise - attenuation
    return Simulation(
        scenario=scenario, truth=truth, period=period, t=trajectory.t,
        truth_states=np.concatenate([trajectory.position, trajectory.velocity], axis=1),
        attitude=trajectory.attitude, offsets_world=offsets, node_positions=positions,
        rss=rss, nlos_mask=nlos_mask)


def calibration_fit(truth: PathLossModel, rng: np.random.Generator, max_range: float | None = None,
                    samples: int = CALIBRATION_SAMPLES,
                    distance_range: tuple[float, float] = CALIBRATION_RANGE_M) -> LogDistance:
    """Fit a log-distance model to ``samples`` calibration readings drawn from ``truth``.

    Distances are uniform over ``distance_range``; with ``max_range`` only readings within it enter
    the fit (the paper's "Log model (8.1 m)"). The fit's σ is its residual spread, so a model that
    does not match the truth's shape carries the misfit in its σ, as a deployer's fit would.
    """
    distance = rng.uniform(*distance_range, size=samples)
    rss = truth.mean_rss(distance) + rng.normal(0.0, truth.sigma, size=samples)
    return fit_log_distance(distance, rss, max_range=max_range).model
