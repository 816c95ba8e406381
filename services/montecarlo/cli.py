"""Monte Carlo study of the cooperative EKF against the posterior Cramér-Rao bound.

Simulates R runs of a scenario (SPEC §2, or a TOML file from configs/scenarios/), tracks all of
them at once with the batched EKF, and prints tables laid out like the paper's Table 1: rows are
scenario × number of nodes (× robust variant), columns are the filter's path-loss models. Each
table gives one metric: mean host error, RMSE, the PCRB on the same trajectory, RMSE/PCRB, and the
share of lost tracks (final host error over 3 m).

example:
  cofuse montecarlo --scenario paper-2d --runs 200 --seed 1 --nodes 1,2 --truth log --filter-model all
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec
from cofuse.services.montecarlo.study import (
    DEFAULT_P0_POSITION_STD_M,
    DEFAULT_P0_VELOCITY_STD_M_S,
    DEFAULT_PERIOD_S,
    DEFAULT_Q,
    FILTER_MODELS,
    ROBUST_KINDS,
    MonteCarloConfig,
    format_tables,
    run_study,
    write_json,
    write_plot,
)
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, ScenarioError

EXIT_USAGE = 2


def _choices(all_values: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        if text == "all":
            return all_values
        values = tuple(part.strip() for part in text.split(",") if part.strip())
        unknown = [value for value in values if value not in all_values]
        if unknown or not values:
            raise argparse.ArgumentTypeError(f"expected 'all' or a comma-separated list of "
                                             f"{', '.join(all_values)}; got {text!r}")
        return values
    return parse


def _node_counts(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected node counts such as 1,2; got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True,
                        help=f"built-in scenario ({', '.join(BUILTIN_SCENARIOS)}), a name from "
                             f"configs/scenarios/, or a path to a scenario TOML file")
    parser.add_argument("--runs", type=int, required=True, help="number of Monte Carlo runs R, tracked at once")
    parser.add_argument("--seed", type=int, required=True, help="random seed; the same seed gives the same results")
    parser.add_argument("--nodes", type=_node_counts, default=(1, 2),
                        help="comma-separated numbers of nodes M to study; M = 1 is the host alone (default 1,2)")
    parser.add_argument("--truth", choices=("log", "ieee"), default="log",
                        help="path-loss model the readings are drawn from: the paper's log fit or IEEE 802.15.4 (default log)")
    parser.add_argument("--filter-model", type=_choices(FILTER_MODELS), default=FILTER_MODELS,
                        help="filter path-loss model(s): log (paper's fit), log8.1 (log fit to calibration "
                             "readings within 8.1 m), ieee, fitted (log fit to all calibration readings), "
                             "a comma-separated list, or all (default all)")
    parser.add_argument("--nlos", type=float, default=0.0,
                        help="share of readings made non-line-of-sight, attenuated by N(8, 5²) dB; "
                             "when above 0 the clean run is shown as reference (default 0)")
    parser.add_argument("--robust", type=_choices(ROBUST_KINDS), default=("none",),
                        help="EKF update: none, huber (IRLS re-weighting), gate (χ² NIS gate), "
                             "a comma-separated list, or all (default none)")
    parser.add_argument("--period", type=float, default=DEFAULT_PERIOD_S,
                        help=f"sample period in seconds: one reading per node and RN each period (default {DEFAULT_PERIOD_S})")
    parser.add_argument("--q", type=float, default=DEFAULT_Q,
                        help=f"white-noise acceleration intensity of the motion model, m²/s³, shared by "
                             f"the filter and the bound (default {DEFAULT_Q})")
    parser.add_argument("--p0-position-std", type=float, default=DEFAULT_P0_POSITION_STD_M,
                        help=f"prior position std in metres; initial estimates are drawn from it (default {DEFAULT_P0_POSITION_STD_M})")
    parser.add_argument("--p0-velocity-std", type=float, default=DEFAULT_P0_VELOCITY_STD_M_S,
                        help=f"prior velocity std in m/s (default {DEFAULT_P0_VELOCITY_STD_M_S})")
    parser.add_argument("--unconstrained", action="store_true",
                        help="do not hold the position estimate inside the scenario's bounds (by default "
                             "it is projected into them after each update: the floor plan is known)")
    parser.add_argument("--json", type=Path, help="write the table rows as a JSON list to this file")
    parser.add_argument("--plot", type=Path, help="write a PNG of error over time and its CDF to this file")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")


def run(args: argparse.Namespace) -> int:
    try:
        # convert() type-checks every field, then MonteCarloConfig.__post_init__ checks the values.
        config = msgspec.convert(dict(
            scenario=args.scenario, runs=args.runs, seed=args.seed, nodes=args.nodes, truth=args.truth,
            filter_models=args.filter_model, nlos=args.nlos, robust=args.robust, period=args.period,
            q=args.q, p0_position_std=args.p0_position_std, p0_velocity_std=args.p0_velocity_std,
            constrain=not args.unconstrained,
            json_path=None if args.json is None else str(args.json),
            plot_path=None if args.plot is None else str(args.plot), progress=not args.no_progress),
            MonteCarloConfig)
    except (ValueError, msgspec.ValidationError) as error:
        print(f"cofuse montecarlo: {error}", file=sys.stderr)
        return EXIT_USAGE
    return main(config)


def main(config: MonteCarloConfig) -> int:
    try:
        result = run_study(config)
    except (ScenarioError, ValueError) as error:
        print(f"cofuse montecarlo: {error}", file=sys.stderr)
        return EXIT_USAGE
    print(format_tables(result))
    if config.json_path is not None:
        write_json(result.rows, Path(config.json_path))
        print(f"\nwrote {len(result.rows)} rows to {config.json_path}")
    if config.plot_path is not None:
        write_plot(result, Path(config.plot_path))
        print(f"wrote plot to {config.plot_path}")
    return 0
