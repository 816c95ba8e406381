"""Benchmark of one formation update: the filterpy reference engine against the batched engine.

A formation update is one predict and one update of a formation of M = 2 nodes with N = 10 RNs,
i.e. 20 readings (the paper-2d scenario). Both engines are timed in the same process on the same
simulated readings, for K formations at once; the figure is the median wall time of a step divided
by K. The median of many steps resists the noise of a shared machine better than the mean, and
one untimed warm-up step keeps first-call costs (imports, allocation) out of the figure.

filterpy loops over its K filters in Python, so its cost per formation does not fall with K; it is
still measured at every K (for at least `budget` seconds or two steps) rather than extrapolated,
so the ratio in each row comes from two measurements taken side by side.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import msgspec
import numpy as np
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterpyEngine,
    FilterSettings,
    RssMeasurementModel,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.scenarios import load_scenario
from cofuse.shared.simulate import simulate

DEFAULT_KS: tuple[int, ...] = (1, 10, 100, 1000, 10000)
BENCH_SCENARIO = "paper-2d"
BENCH_NODES = 2
PERIOD_S = 0.1
# Readings held in memory are capped at this many formation-steps (20 floats each).
MAX_FORMATION_STEPS = 400_000
MAX_STEPS = 600


class BenchRow(msgspec.Struct, frozen=True):
    K: int
    filterpy_us: float
    batched_us: float
    speedup: float


def _time_steps(engine, readings: np.ndarray, offsets: np.ndarray, budget_s: float) -> float:
    """Median seconds of one predict + update over as many steps as fit in the budget (≥ 1 timed)."""
    K = readings.shape[0]
    step = np.full(K, PERIOD_S)
    durations: list[float] = []
    started = time.perf_counter()
    for k in range(readings.shape[1]):
        offsets_k = np.broadcast_to(offsets[k], (K, *offsets.shape[1:]))
        begin = time.perf_counter()
        engine.predict(step)
        engine.update(readings[:, k], offsets_k)
        end = time.perf_counter()
        if k > 0:  # step 0 warms the engine up
            durations.append(end - begin)
            if end - started >= budget_s:
                break
    return float(np.median(durations))


def benchmark_engine(ks: tuple[int, ...] = DEFAULT_KS, budget_s: float = 1.0, seed: int = 0,
                     report: Callable[[BenchRow], None] | None = None) -> list[BenchRow]:
    """Time both engines at each K; ``report`` sees each row as soon as it is measured."""
    scenario = load_scenario(BENCH_SCENARIO)
    settings = FilterSettings(D=scenario.D)
    measurement = RssMeasurementModel(scenario.rn_positions, PAPER_LOG, None, None)
    rng = np.random.default_rng(seed)
    rows = []
    for K in ks:
        steps = int(min(MAX_STEPS, max(3, MAX_FORMATION_STEPS // K)))
        simulation = simulate(scenario, truth=PAPER_LOG, period=PERIOD_S, runs=K, rng=rng, nodes=BENCH_NODES,
                              duration=min(scenario.duration, (steps - 1) * PERIOD_S))
        S = simulation.truth_states.shape[1]
        P0 = np.broadcast_to(np.diag([1.0] * scenario.D + [0.25] * scenario.D), (K, S, S))
        x0 = simulation.truth_states[0] + rng.normal(0.0, 0.5, size=(K, S))
        per_engine = {}
        for name, engine_type in (("filterpy", FilterpyEngine), ("batched", BatchedEngine)):
            engine = engine_type(settings, measurement, x0.copy(), P0.copy())
            per_engine[name] = _time_steps(engine, simulation.rss, simulation.offsets_world, budget_s) / K * 1e6
        row = BenchRow(K=K, filterpy_us=per_engine["filterpy"], batched_us=per_engine["batched"],
                       speedup=per_engine["filterpy"] / per_engine["batched"])
        rows.append(row)
        if report is not None:
            report(row)
    return rows
