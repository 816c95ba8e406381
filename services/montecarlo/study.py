"""The Monte Carlo study: the cooperative EKF on simulated runs, against the posterior CRB.

One study is one scenario and one truth model. For every number of nodes M, robust variant and
filter model it runs all R runs at once through the batched EKF engine (K = R) and compares the
host-position error with the PCRB of the same trajectory. The layout follows the paper's Table 1:
rows are scenario × nodes (× robust variant, × NLOS share), columns are filter models.

Fairness and validity, by construction:
- Every row of a study sees the same runs: one simulation with the most nodes, sliced to fewer
  (the host's readings are the same noise for M = 1 and M = 2), and one draw of initial estimates.
- The clean reference (shown whenever NLOS is on) is the same Gaussian noise without the NLOS
  attenuation, so "how much worse" compares like with like.
- The filter starts from x̂₀ ~ N(x₀, P0) and the PCRB uses the same P0 and the same q, so the bound
  is the Bayesian bound for exactly this estimator's prior. The trajectory itself is deterministic
  (no process noise), so a well-tuned filter can come out below the bound (RMSE/PCRB < 1).
- With NLOS readings the bound is still the Gaussian one: it is the clean-channel reference.

The track is held inside the scenario's space (`constrain`, on by default): after each update the
host position estimate is projected onto the box of the space (estimate projection, the standard
way of putting a hard state constraint on a Kalman filter; D. Simon, "Kalman filtering with state
constraints", IET Control Theory & Applications 4(8), 2010). A walk that starts near the end of a
corridor has RNs on one side only, so its RSS have a near-mirror solution behind the end wall;
without the constraint, a few NLOS readings early on can tip a track into it, where it stays for
tens of seconds. A deployer knows the floor plan, so the constraint is information the filter
legitimately has. The bound does not use it; it is inactive wherever the track is inside.

Metrics, with e = ‖x̂_host − x_host‖ over all runs and all samples after each update:
mean error = mean(e); RMSE = sqrt(mean(e²)); PCRB = sqrt(mean over time of the trace of the
position block of the bound); lost = share of runs whose final error exceeds `LOST_TRACK_M`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np
from cofuse.shared.bounds import pcrb_position_rms, posterior_crb
from cofuse.shared.ekf import (
    BatchedEngine,
    FilterSettings,
    RobustUpdate,
    RssMeasurementModel,
)
from cofuse.shared.pathloss import PAPER_IEEE, PAPER_LOG, PathLossModel
from cofuse.shared.scenarios import Scenario, load_scenario
from cofuse.shared.simulate import Simulation, calibration_fit, simulate
from tqdm import tqdm

TruthName = Literal["log", "ieee"]
FilterModelName = Literal["log", "log8.1", "ieee", "fitted"]
RobustName = Literal["none", "huber", "gate"]

# In the paper's column order, then the full-range fit.
FILTER_MODELS: tuple[str, ...] = ("log", "log8.1", "ieee", "fitted")
ROBUST_KINDS: tuple[str, ...] = ("none", "huber", "gate")
COLUMN_TITLES = {"log": "Log", "log8.1": "Log (8.1 m)", "ieee": "IEEE", "fitted": "Fitted"}
TRUTH_MODELS: dict[str, PathLossModel] = {"log": PAPER_LOG, "ieee": PAPER_IEEE}

# The paper's "Log model (8.1 m)": fitted only on readings within this range.
LOG81_MAX_RANGE_M = 8.1
# A track whose final host error exceeds this is counted as lost (issue 3).
LOST_TRACK_M = 3.0

# Tuning a deployer can defend (docs/estimation.md, "Tuning"):
# q: a walker's velocity wanders by about sqrt(q·1 s) ≈ 0.22 m/s within a second, which covers
#    speeding up, slowing down and the turns of the built-in curves (centripetal ≤ 0.13 m/s²).
DEFAULT_Q = 0.05
# P0: a first fix from RSS is good to about a metre; the walking speed to about 0.5 m/s.
DEFAULT_P0_POSITION_STD_M = 1.0
DEFAULT_P0_VELOCITY_STD_M_S = 0.5
DEFAULT_PERIOD_S = 0.1


class MonteCarloConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """What one `cofuse montecarlo` run studies."""

    scenario: str
    runs: int
    seed: int
    nodes: tuple[int, ...] = (1, 2)
    truth: TruthName = "log"
    filter_models: tuple[FilterModelName, ...] = FILTER_MODELS
    nlos: float = 0.0
    robust: tuple[RobustName, ...] = ("none",)
    period: float = DEFAULT_PERIOD_S
    q: float = DEFAULT_Q
    p0_position_std: float = DEFAULT_P0_POSITION_STD_M
    p0_velocity_std: float = DEFAULT_P0_VELOCITY_STD_M_S
    constrain: bool = True
    json_path: str | None = None
    plot_path: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError(f"runs must be at least 1, not {self.runs}")
        if self.seed < 0:
            raise ValueError(f"seed must not be negative, not {self.seed}")
        for key in ("nodes", "filter_models", "robust"):
            values = getattr(self, key)
            if not values or len(set(values)) != len(values):
                raise ValueError(f"{key} must be a non-empty list without repeats, not {list(values)}")
        if min(self.nodes) < 1:
            raise ValueError(f"nodes must be at least 1, not {list(self.nodes)}")
        if not 0.0 <= self.nlos < 1.0:
            raise ValueError(f"nlos is a fraction of readings in [0, 1), not {self.nlos}")
        for key in ("period", "q", "p0_position_std", "p0_velocity_std"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be positive, not {value}")


class MonteCarloRow(msgspec.Struct, frozen=True):
    """One row of the results table, as written by `--json` (docs/estimation.md has the schema)."""

    scenario: str
    nodes: int
    truth: str
    filter_model: str
    robust: str
    nlos: float
    period_s: float
    runs: int
    mean_error_m: float
    rmse_m: float
    pcrb_m: float
    rmse_over_pcrb: float
    lost_fraction: float
    seed: int
    q: float
    p0_position_std_m: float
    p0_velocity_std_m_s: float
    steps: int
    duration_s: float
    rejected_fraction: float
    constrained: bool


@dataclass(frozen=True)
class RowResult:
    row: MonteCarloRow
    errors: np.ndarray  # (R, T) host-position error after each update, metres


@dataclass(frozen=True)
class StudyResult:
    config: MonteCarloConfig
    scenario: Scenario
    t: np.ndarray  # (T,)
    results: list[RowResult]

    @property
    def rows(self) -> list[MonteCarloRow]:
        return [result.row for result in self.results]


@dataclass(frozen=True)
class FilterModel:
    """A filter's path-loss model and the link length it was fitted for (None: any length).

    A reading weaker than the model's mean RSS at ``max_range`` is outside what the model knows
    and is not used.
    """

    path_loss: PathLossModel
    max_range: float | None = None


def filter_models(names: tuple[str, ...], truth: PathLossModel,
                  seed: np.random.SeedSequence) -> dict[str, FilterModel]:
    """The filter's model for each column name.

    `fitted` and `log8.1` come from one calibration campaign drawn from the truth (the same
    readings; log8.1 keeps those within 8.1 m), so selecting columns does not change any of them.
    log8.1 is only valid within 8.1 m, the range it was fitted on, and says so.
    """
    models: dict[str, FilterModel] = {}
    for name in names:
        if name == "log":
            models[name] = FilterModel(PAPER_LOG)
        elif name == "ieee":
            models[name] = FilterModel(PAPER_IEEE)
        else:
            rng = np.random.default_rng(seed)
            max_range = LOG81_MAX_RANGE_M if name == "log8.1" else None
            models[name] = FilterModel(calibration_fit(truth, rng, max_range=max_range), max_range)
    return models


def initial_covariance(D: int, position_std: float, velocity_std: float) -> np.ndarray:
    return np.diag([position_std**2] * D + [velocity_std**2] * D)


def track(simulation: Simulation, model: FilterModel, settings: FilterSettings,
          x0: np.ndarray, P0: np.ndarray, constrain: bool = True,
          progress: tqdm | None = None) -> tuple[np.ndarray, float]:
    """Run the batched EKF over every run of ``simulation`` at once.

    The prior x̂₀ ~ N(x₀, P0) is the estimate before the first readings; each sample is then
    predict (over the time since the previous sample) and update, and with ``constrain`` the
    position estimate is projected into the scenario's box. A model with a fitted range uses only
    the readings it places within that range (RSS at or above its mean RSS at ``max_range``), as
    the paper meant its 8.1 m model to be used; selecting on the predicted distance instead was
    tried and is worse: a track that drifts then ignores the very links that would pull it back.
    Returns the host-position error (R, T) after each update and the share of readings the robust
    update rejected.
    """
    D = simulation.scenario.D
    K = simulation.runs
    rn_positions = simulation.scenario.rn_positions
    measurement = RssMeasurementModel(rn_positions, model.path_loss, None, None)
    engine = BatchedEngine(settings, measurement, x0, np.broadcast_to(P0, (K, *P0.shape)).copy())
    lo, hi = simulation.scenario.bounds
    floor = -np.inf if model.max_range is None else float(model.path_loss.mean_rss(np.array(model.max_range)))
    errors = np.empty((K, len(simulation.t)))
    rejected = 0
    for k, step in enumerate(simulation.time_steps):
        engine.predict(np.full(K, step))
        offsets = np.broadcast_to(simulation.offsets_world[k], (K, *simulation.offsets_world.shape[1:]))
        z = simulation.rss[:, k]
        z = np.where(z >= floor, z, np.nan) if model.max_range is not None else z
        report = engine.update(z, offsets)
        rejected += int(np.sum(report.rejected))
        if constrain:
            np.clip(engine.x[:, :D], lo, hi, out=engine.x[:, :D])
        errors[:, k] = np.linalg.norm(engine.x[:, :D] - simulation.host_positions[k], axis=1)
        if progress is not None:
            progress.update()
    return errors, rejected / simulation.rss.size


def run_study(config: MonteCarloConfig) -> StudyResult:
    """Run every row of the study; the same seed gives the same numbers."""
    scenario = load_scenario(config.scenario)
    if max(config.nodes) > scenario.max_nodes:
        raise ValueError(f"scenario {scenario.name!r} defines {scenario.max_nodes} nodes; "
                         f"cannot run with {max(config.nodes)}")
    truth = TRUTH_MODELS[config.truth]
    calibration_seed, simulation_seed, initial_seed = np.random.SeedSequence(config.seed).spawn(3)
    models = filter_models(config.filter_models, truth, calibration_seed)

    # (nlos share, robust kind) variants: the study's own, plus the clean reference under NLOS.
    variants = [(config.nlos, kind) for kind in config.robust]
    if config.nlos > 0:
        variants.insert(0, (0.0, "none"))
    simulations = {
        nlos: simulate(scenario, truth=truth, period=config.period, runs=config.runs,
                       rng=np.random.default_rng(simulation_seed), nodes=max(config.nodes), nlos_fraction=nlos)
        for nlos in sorted({nlos for nlos, _ in variants})
    }
    reference = simulations[config.nlos]
    D = scenario.D
    P0 = initial_covariance(D, config.p0_position_std, config.p0_velocity_std)
    x0 = np.random.default_rng(initial_seed).multivariate_normal(reference.truth_states[0], P0, size=config.runs)

    steps = len(reference.t)
    total = steps * len(config.nodes) * len(variants) * len(models)
    results: list[RowResult] = []
    with tqdm(total=total, desc=f"{scenario.name} truth={config.truth}", unit="step",
              disable=not config.progress, leave=False) as progress:
        for nodes in sorted(config.nodes):
            view = reference.first_nodes(nodes)
            bound = posterior_crb(view.host_positions, view.offsets_world, view.time_steps, config.q, P0,
                                  scenario.rn_positions, truth, None)
            pcrb = pcrb_position_rms(bound)
            for nlos, kind in variants:
                simulation = simulations[nlos].first_nodes(nodes)
                settings = FilterSettings(D=D, q=config.q, robust=RobustUpdate(kind=kind))
                for name, model in models.items():
                    errors, rejected = track(simulation, model, settings, x0, P0, config.constrain, progress)
                    rmse = float(np.sqrt(np.mean(errors**2)))
                    row = MonteCarloRow(
                        scenario=scenario.name, nodes=nodes, truth=config.truth, filter_model=name,
                        robust=kind, nlos=nlos, period_s=config.period, runs=config.runs,
                        mean_error_m=float(np.mean(errors)), rmse_m=rmse, pcrb_m=pcrb,
                        rmse_over_pcrb=rmse / pcrb, lost_fraction=float(np.mean(errors[:, -1] > LOST_TRACK_M)),
                        seed=config.seed, q=config.q, p0_position_std_m=config.p0_position_std,
                        p0_velocity_std_m_s=config.p0_velocity_std, steps=steps,
                        duration_s=float(reference.t[-1]), rejected_fraction=rejected,
                        constrained=config.constrain)
                    results.append(RowResult(row=row, errors=errors))
    return StudyResult(config=config, scenario=scenario, t=reference.t, results=results)


# ---------------------------------------------------------------------------------------------------
# Output

_METRICS = (
    ("Mean tracking error (m)", "mean_error_m", "{:.4f}"),
    ("RMSE (m)", "rmse_m", "{:.4f}"),
    ("PCRB (m)", "pcrb_m", "{:.4f}"),
    ("RMSE / PCRB", "rmse_over_pcrb", "{:.3f}"),
    ("Lost tracks (%)", "lost_fraction", "{:.1%}"),
)


def format_tables(result: StudyResult) -> str:
    """The study as text tables laid out like the paper's Table 1, one block per metric."""
    config = result.config
    rows = result.rows
    columns = [name for name in FILTER_MODELS if name in config.filter_models]
    show_variant = len(config.robust) > 1 or config.nlos > 0
    keys = list(dict.fromkeys((row.nodes, row.nlos, row.robust) for row in rows))
    cell = {(row.nodes, row.nlos, row.robust, row.filter_model): row for row in rows}
    header = ["scenario", "nodes"] + (["robust", "nlos"] if show_variant else [])
    label_rows = [[result.scenario.name, str(nodes)] + ([robust, f"{nlos:g}"] if show_variant else [])
                  for nodes, nlos, robust in keys]
    label_width = [max(len(header[i]), *(len(r[i]) for r in label_rows)) for i in range(len(header))]
    column_width = [max(len(COLUMN_TITLES[name]), 8) for name in columns]

    lines = [f"{result.scenario.name}: truth {config.truth}, {config.runs} runs, seed {config.seed}, "
             f"period {config.period:g} s, {len(result.t)} steps, q {config.q:g} m²/s³, "
             f"P0 std {config.p0_position_std:g} m / {config.p0_velocity_std:g} m/s, NLOS {config.nlos:g}, "
             f"track {'held inside the space' if config.constrain else 'unconstrained'}"]
    for title, attribute, fmt in _METRICS:
        lines += ["", title]
        lines.append("  ".join(h.ljust(w) for h, w in zip(header, label_width)) + " | "
                     + "  ".join(COLUMN_TITLES[name].rjust(w) for name, w in zip(columns, column_width)))
        for key, labels in zip(keys, label_rows):
            values = [fmt.format(getattr(cell[(*key, name)], attribute)) for name in columns]
            lines.append("  ".join(v.ljust(w) for v, w in zip(labels, label_width)) + " | "
                         + "  ".join(v.rjust(w) for v, w in zip(values, column_width)))
    return "\n".join(lines)


_JSON_ENCODER = msgspec.json.Encoder()


def write_json(rows: list[MonteCarloRow], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(msgspec.json.format(_JSON_ENCODER.encode(rows), indent=2) + b"\n")


def write_plot(result: StudyResult, path: Path) -> None:
    """A PNG with the mean error over time and the error CDF, one curve per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (over_time, cdf) = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    for item in result.results:
        row = item.row
        label = f"M={row.nodes} {row.filter_model} robust={row.robust}" + (f" nlos={row.nlos:g}" if result.config.nlos else "")
        over_time.plot(result.t, item.errors.mean(axis=0), label=label, linewidth=1)
        ordered = np.sort(item.errors.ravel())
        cdf.plot(ordered, np.arange(1, ordered.size + 1) / ordered.size, label=label, linewidth=1)
    over_time.set(xlabel="time (s)", ylabel="mean host error over runs (m)",
                  title=f"{result.scenario.name}, truth {result.config.truth}, {result.config.runs} runs")
    cdf.set(xlabel="host error (m)", ylabel="share of samples", title="error CDF (all runs and samples)")
    cdf.set_xlim(left=0)
    for axis in (over_time, cdf):
        axis.grid(True, alpha=0.3)
    cdf.legend(fontsize="x-small", loc="lower right", ncol=1 + len(result.results) // 12)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
