"""Endless, wall-clock simulation of a site's formations, for the simulated hardware services.

The estimation core's `simulate` draws one walk of a scenario's path. Simulated hardware has to
run for as long as it is left running, in real time, with several formations in the same
space, and the coordinator and IMU simulators (separate processes) must agree on where each
formation is without talking to each other. So:

- every formation walks the scenario's path back and forth (`FormationWalk`): lap 0 forward,
  lap 1 backward, ..., each lap lasting a whole number of beacon periods;
- time is the wall clock in integer nanoseconds, measured from a shared `epoch_ns`; formation k
  of K is `k / K` of a cycle (two laps) ahead, so K formations are spread along the path;
- the RSS of one lap comes from one `simulate()` call (seeded by seed, formation and lap), so a
  run is reproducible from (seed, epoch) alone.

The simulated formations are the site file's: its reference-node positions and each formation's
body offsets replace the scenario's (`site_scenario`), so ingest's surveyed distances and the
fuser's offsets describe exactly what was simulated.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple

import numpy as np
from cofuse.shared.pathloss import PAPER_IEEE, PAPER_LOG, PathLossModel
from cofuse.shared.scenarios import Scenario, ScenarioError, Trajectory
from cofuse.shared.simulate import Simulation, simulate
from cofuse.shared.site import Formation, Site

log = logging.getLogger(__name__)

TRUTH_MODELS: dict[str, PathLossModel] = {"log": PAPER_LOG, "ieee": PAPER_IEEE}
DEFAULT_PERIOD_S = 0.1
NS = 1_000_000_000


def site_scenario(scenario: Scenario, site: Site, formation: Formation) -> Scenario:
    """`scenario` with the site's reference nodes and `formation`'s body offsets.

    Raises ScenarioError if the site does not fit the scenario (other dimension, an RN or a node
    path outside the scenario's space)."""
    if site.dim != scenario.D:
        raise ScenarioError(f"site {site.site!r} is {site.dim}-D but scenario {scenario.name!r} "
                            f"is {scenario.D}-D")
    return dataclasses.replace(
        scenario,
        rn_positions=np.array([rn.position for rn in site.reference_nodes], dtype=float),
        body_offsets=np.array(formation.body_offsets, dtype=float))


class FormationWalk:
    """Formation `index` of `count` walking `scenario`'s path back and forth from `epoch_ns`."""

    def __init__(self, scenario: Scenario, *, period_ns: int, index: int, count: int,
                 epoch_ns: int) -> None:
        self.period_ns = period_ns
        self.epoch_ns = epoch_ns
        samples = int(scenario.duration * NS // period_ns)
        if samples < 1:
            raise ScenarioError(f"scenario {scenario.name!r} lasts {scenario.duration:.3f} s, "
                                f"less than one period of {period_ns / NS} s")
        self.lap_ns = samples * period_ns
        self.lap_s = self.lap_ns / NS
        cycle_periods = 2 * samples
        self.phase_ns = (index * cycle_periods // count) * period_ns
        self._laps = (scenario, self._reversed(scenario))

    @staticmethod
    def _reversed(scenario: Scenario) -> Scenario:
        try:
            return dataclasses.replace(scenario, path=scenario.path[::-1].copy())
        except ScenarioError as exc:
            # Turned around, a formation would leave the space: restart each lap from the
            # beginning instead (a jump in the truth once per lap).
            log.warning("scenario %r cannot be walked backwards (%s); every lap starts over",
                        scenario.name, exc)
            return scenario

    def locate(self, t_ns: int) -> tuple[int, int]:
        """(lap number, nanoseconds into that lap) at wall time `t_ns`."""
        elapsed = t_ns - self.epoch_ns + self.phase_ns
        return elapsed // self.lap_ns, elapsed % self.lap_ns

    def scenario(self, lap: int) -> Scenario:
        return self._laps[lap % 2]


class BeaconTruth(NamedTuple):
    """One beacon period of one formation: where it really is and what the RNs measured."""

    position: np.ndarray  # (D,)
    velocity: np.ndarray  # (D,)
    attitude: np.ndarray  # (3,) roll, pitch, yaw
    node_positions: np.ndarray  # (M, D)
    rss: np.ndarray  # (M, N) dBm, NaN = the RN did not hear that node's beacon


class BeaconSimulator:
    """RSS and truth of one formation at each beacon time (a multiple of the period after the
    epoch), from `simulate()` one lap at a time. `loss` is the chance that an RN misses a beacon;
    `height_delta` (M, N), the node heights minus the RN heights of a site with heights
    (`Site.height_delta`), makes the RSS that of the slant ranges."""

    def __init__(self, walk: FormationWalk, *, truth: PathLossModel, seed: int, index: int,
                 loss: float = 0.0, nlos_fraction: float = 0.0,
                 height_delta: np.ndarray | None = None) -> None:
        self.walk = walk
        self.height_delta = height_delta
        self.truth = truth
        self.seed = seed
        self.index = index
        self.loss = loss
        self.nlos_fraction = nlos_fraction
        self._cache: dict[int, Simulation] = {}

    def _lap(self, lap: int) -> Simulation:
        if lap not in self._cache:
            if len(self._cache) >= 2:
                self._cache.pop(min(self._cache))
            rng = np.random.default_rng([self.seed, self.index, lap & 0xFFFFFFFF])
            scenario = self.walk.scenario(lap)
            simulation = simulate(scenario, truth=self.truth, period=self.walk.period_ns / NS,
                                  runs=1, rng=rng, nodes=scenario.max_nodes,
                                  nlos_fraction=self.nlos_fraction, duration=self.walk.lap_s,
                                  height_delta=self.height_delta)
            if self.loss > 0:
                missed = rng.random(simulation.rss.shape) < self.loss
                simulation = dataclasses.replace(simulation,
                                                 rss=np.where(missed, np.nan, simulation.rss))
            self._cache[lap] = simulation
        return self._cache[lap]

    def at(self, t_ns: int) -> BeaconTruth:
        lap, into = self.walk.locate(t_ns)
        simulation = self._lap(lap)
        k = into // self.walk.period_ns
        D = simulation.scenario.D
        M = simulation.nodes
        return BeaconTruth(position=simulation.truth_states[k, :D],
                           velocity=simulation.truth_states[k, D:],
                           attitude=simulation.attitude[k],
                           node_positions=simulation.node_positions[k],
                           rss=simulation.rss[0, k].reshape(M, -1))


class AttitudeWalk:
    """The true attitude of one formation sampled at an IMU's rate (no RSS)."""

    def __init__(self, walk: FormationWalk, rate_hz: float) -> None:
        self.walk = walk
        self.sample_ns = round(NS / rate_hz)
        self._cache: dict[int, Trajectory] = {}

    def at(self, t_ns: int) -> np.ndarray:
        """(3,) roll, pitch, yaw at the IMU sample at or before `t_ns`."""
        lap, into = self.walk.locate(t_ns)
        if lap not in self._cache:
            if len(self._cache) >= 2:
                self._cache.pop(min(self._cache))
            self._cache[lap] = self.walk.scenario(lap).trajectory(self.sample_ns / NS,
                                                                  self.walk.lap_s)
        attitude = self._cache[lap].attitude
        return attitude[min(into // self.sample_ns, len(attitude) - 1)]
