"""Benchmarks of the estimation core. These measure, they do not pass or fail.

  cofuse bench engine [--json PATH]   one formation update (predict + update, M = 2, N = 10,
                                      20 readings): filterpy engine vs batched engine at
                                      K = 1, 10, 100, 1000, 10000 formations
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec

EXIT_USAGE = 2


class EngineBenchConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    ks: tuple[int, ...]
    budget_s: float
    json_path: str | None = None

    def __post_init__(self) -> None:
        if not self.ks or min(self.ks) < 1:
            raise ValueError(f"every K must be at least 1, got {list(self.ks)}")
        if not self.budget_s > 0:
            raise ValueError(f"budget must be positive, not {self.budget_s}")


def _ks(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected batch sizes such as 1,10,100; got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benchmarks = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    engine = benchmarks.add_parser("engine", help="filterpy vs batched EKF engine, µs per formation update",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    engine.add_argument("--json", type=Path, help="write rows {K, filterpy_us, batched_us, speedup} to this file")
    engine.add_argument("--ks", type=_ks, default=(1, 10, 100, 1000, 10000),
                        help="comma-separated numbers of formations K per batch (default 1,10,100,1000,10000)")
    engine.add_argument("--budget", type=float, default=1.0,
                        help="seconds of timed steps per engine and K; at least two steps are always run (default 1)")


def run(args: argparse.Namespace) -> int:
    try:
        config = msgspec.convert(dict(ks=args.ks, budget_s=args.budget,
                                      json_path=None if args.json is None else str(args.json)),
                                 EngineBenchConfig)
    except (ValueError, msgspec.ValidationError) as error:
        print(f"cofuse bench {args.benchmark}: {error}", file=sys.stderr)
        return EXIT_USAGE
    return main(config)


def main(config: EngineBenchConfig) -> int:
    from cofuse.services.bench.engine import benchmark_engine

    print("one formation update (predict + update), M = 2 nodes, N = 10 RNs, 20 readings; "
          "median step time / K")
    print(f"{'K':>6}  {'filterpy µs':>12}  {'batched µs':>11}  {'speedup':>8}")

    def show(row) -> None:
        print(f"{row.K:>6}  {row.filterpy_us:>12.2f}  {row.batched_us:>11.3f}  {row.speedup:>7.1f}×", flush=True)

    rows = benchmark_engine(config.ks, config.budget_s, report=show)
    if config.json_path is not None:
        path = Path(config.json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(msgspec.json.format(msgspec.json.encode(rows), indent=2) + b"\n")
        print(f"wrote {len(rows)} rows to {path}")
    return 0
