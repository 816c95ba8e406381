"""Benchmarks. These measure, they do not pass or fail.

  cofuse bench engine [--json PATH]   one formation update (predict + update, M = 2, N = 10,
                                      20 readings): filterpy engine vs batched engine at
                                      K = 1, 10, 100, 1000, 10000 formations
  cofuse bench fuser --formations K[,K...] [--duration S] [--imu-rate HZ] [--json PATH]
                                      the fuser's CPU time per formation-update on the load
                                      generator's message stream, without transport, and its
                                      ratio to the batched engine's
  cofuse bench pipeline --formations K[,K...] [--rate HZ] [--imu-rate HZ] [--duration S]
                        [--fusers F] [--routers 1|2] [--transport-only] [--json PATH]
                                      the live pipeline as separate processes (router(s),
                                      fusers, a load generator, a consumer) under K formations:
                                      estimates offered and delivered, latency split into the
                                      attitude wait and the processing, CPU and memory of each
                                      process, and the knee over the list of K; with
                                      --transport-only, relays that fuse nothing in place of
                                      the fusers (the floor)
  cofuse bench load ..., cofuse bench consume ..., cofuse bench relay ...
                                      the load generator, the consumer and the relay that
                                      `bench pipeline` starts as processes of their own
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


PIPELINE_HELP = """\
The live pipeline under a generated load, every part a separate OS process on this machine
(loopback only): the router(s), F `cofuse fuse` processes with a pinned model, an independent
consumer of every estimate and a load generator that publishes what ingest and attitude publish
for K two-node formations walking the paper-2d corridor (one RssBatch per MN per beacon round
with its ten RN readings, and each MN's attitude), on their keys, spread over each period. Run
once per K, fresh processes each time.

Reported per K: estimates offered (rounds in the measured window) and delivered per second (a
round is delivered by an estimate that used all its readings), the share lost, the messages the
fusers' inboxes dropped (`inbox_full` of their Health), the latency from each round's reading
time to the consumer receiving its estimate (p50, p99, max) split into the wait for the
bracketing attitude sample (from the generator's schedule) and the processing after it, the
longest wait in a fuser's inbox (`qage`, from their Health), each process's CPU share (1.0 = one
core) and memory, fuser CPU time per formation-update, and the generator's lag behind its
schedule (`!` when it did not keep up). Under a row with loss, in words: where the messages were
lost (on the way to the fusers, in their inboxes, still queued at the end), and what the fusers'
Health showed (inbox depth, oldest queued message, latency p99) before each one's first drop and
before the first lost round. The warm-up is excluded from every figure. Then the knee: the
largest K with nothing lost and processing p99 <= 50 ms.

The F fusers (--fusers) share the formations by rendezvous hashing over their liveliness tokens,
as any number of `cofuse fuse` instances of a site do. With --transport-only each fuser is
replaced by a relay (`cofuse bench relay`) that receives as a fuser does and publishes an
estimate per complete round once its attitude is in, without fusing: what carrying the messages
alone costs the machine, the floor under any fuser at that load.

examples:
  cofuse bench pipeline --formations 50,100 --rate 10 --imu-rate 10 --duration 20 --json out/pipeline.json
  cofuse bench pipeline --formations 1000 --rate 10 --imu-rate 10 --fusers 2 --transport-only
"""


FUSER_HELP = """\
The fuser's own CPU cost per formation-update, without Zenoh: the message stream that `cofuse
bench pipeline`'s load generator publishes for K two-node formations (RssBatch per MN per round
with ten RN readings, each MN's attitude), encoded as on the wire, fed to one Fuser
(services/fuse/fusion.py) in bursts of --burst-ms of message time as the live fuser drains its
inbox. A formation-update is one estimate; its cost covers decoding, grouping, the attitude
lookup, the batched EKF and building the Estimate. The warm-up (every track's start) is fed
first and left out. Also printed: the batched engine's predict + update per formation at the
same K (as `cofuse bench engine` measures it) and the ratio of the two.

example:
  cofuse bench fuser --formations 100,500 --duration 5 --imu-rate 10
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    benchmarks = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    engine = benchmarks.add_parser("engine", help="filterpy vs batched EKF engine, µs per formation update",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    engine.add_argument("--json", type=Path, help="write rows {K, filterpy_us, batched_us, speedup} to this file")
    engine.add_argument("--ks", type=_ks, default=(1, 10, 100, 1000, 10000),
                        help="comma-separated numbers of formations K per batch (default 1,10,100,1000,10000)")
    engine.add_argument("--budget", type=float, default=1.0,
                        help="seconds of timed steps per engine and K; at least two steps are always run (default 1)")

    fuser = benchmarks.add_parser("fuser", help="the fuser's CPU time per formation-update, without transport",
                                  description=FUSER_HELP,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_load_arguments(fuser, "100,500", imu_rate=10.0)
    fuser.add_argument("--duration", type=float, default=5.0, metavar="S",
                       help="seconds of message time measured, after the warm-up (default %(default)s)")
    fuser.add_argument("--warmup", type=float, default=2.0, metavar="S",
                       help="seconds of message time fed first, left out of the figure: the "
                            "tracks start in it (default %(default)s)")
    fuser.add_argument("--burst-ms", type=float, default=10.0, metavar="MS",
                       help="message time per Fuser.take call, as the live loop drains its "
                            "inbox at most every 10 ms (default %(default)s)")
    fuser.add_argument("--json", type=Path, metavar="PATH", help="write the rows to this file")

    pipeline = benchmarks.add_parser("pipeline", help="the live pipeline as processes under K formations",
                                     description=PIPELINE_HELP,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_load_arguments(pipeline, "50,100,200", imu_rate=20.0)
    pipeline.add_argument("--duration", type=float, default=30.0, metavar="S",
                          help="seconds measured, after the warm-up (default %(default)s)")
    pipeline.add_argument("--warmup", type=float, default=3.0, metavar="S",
                          help="seconds of load before the measured window, excluded from the "
                               "figures (default %(default)s)")
    pipeline.add_argument("--fusers", type=int, default=1, metavar="F",
                          help="fuser processes sharing the formations (default %(default)s)")
    pipeline.add_argument("--routers", type=int, choices=(1, 2), default=1,
                          help="1: everything on one router; 2: the generator on the first, "
                               "fusers and consumer on a second connected to it (default %(default)s)")
    pipeline.add_argument("--json", type=Path, metavar="PATH",
                          help="write the rows (docs/scaling.md lists the keys) to this file")
    pipeline.add_argument("--run-dir", type=Path, metavar="DIR",
                          help="keep each run's site file, model, process logs and records in "
                               "DIR/K{K} (default: a temporary directory, removed)")
    pipeline.add_argument("--seed", type=int, default=0, help="seed of the RSS noise (default 0)")
    pipeline.add_argument("--transport-only", action="store_true",
                          help="replace each fuser by a relay that receives as a fuser does and "
                               "publishes an estimate per complete round without fusing "
                               "(services/bench/relay.py): what carrying the messages alone "
                               "costs the machine, the floor under any fuser at that load")

    from cofuse.shared.service import add_service_arguments

    load = benchmarks.add_parser("load", help="the pipeline benchmark's load generator (a process of `bench pipeline`)",
                                 description="Publish RSS batches and attitude for every formation of the site file "
                                             "on the schedule of services/bench/schedule.py (see services/bench/load.py).")
    load.add_argument("--start-ns", type=int, required=True, metavar="NS",
                      help="wall-clock time (ns since the Unix epoch) of the schedule's start")
    load.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="beacon rounds per second (default %(default)s)")
    load.add_argument("--imu-rate", type=float, default=20.0, metavar="HZ", help="attitude samples per second per MN (default %(default)s)")
    load.add_argument("--warmup", type=float, default=3.0, metavar="S", help="seconds before the measured window (default %(default)s)")
    load.add_argument("--duration", type=float, required=True, metavar="S", help="seconds of the measured window")
    load.add_argument("--tail", type=float, default=1.0, metavar="S", help="seconds published after the window (default %(default)s)")
    load.add_argument("--model", type=Path, required=True, metavar="FILE",
                      help="log-distance model (JSON, as `cofuse fuse --model`) the readings are drawn from")
    load.add_argument("--report", type=Path, required=True, metavar="PATH",
                      help="write what was published and the lag behind schedule here (JSON) at the end")
    load.add_argument("--seed", type=int, default=0, help="seed of the RSS noise (default 0)")
    add_service_arguments(load)

    relay = benchmarks.add_parser("relay", help="the fuser stand-in of `bench pipeline --transport-only` (a process of it)",
                                  description="Receive as `cofuse fuse` does and publish an Estimate-sized message "
                                              "per complete round, without fusing (see services/bench/relay.py).")
    relay.add_argument("--instances", required=True, metavar="NAME[,NAME...]",
                       help="every relay instance of the run, this one included: they split the "
                            "formations as fusers do")
    add_service_arguments(relay, instance="relay")

    consume = benchmarks.add_parser("consume", help="the pipeline benchmark's consumer (a process of `bench pipeline`)",
                                    description="Note every estimate's arrival time, formation and t_ns until stopped, "
                                                "then write them to --out (see services/bench/consumer.py).")
    consume.add_argument("--out", type=Path, required=True, metavar="PATH", help="where to write the arrivals (msgpack)")
    add_service_arguments(consume)


def run(args: argparse.Namespace) -> int:
    if args.benchmark == "engine":
        return _run_engine(args)
    if args.benchmark == "pipeline":
        return _run_pipeline(args)
    if args.benchmark == "fuser":
        return _run_fuser(args)
    from cofuse.shared.service import run_service

    if args.benchmark == "load":
        from cofuse.services.bench.load import SERVICE, build_config, main
    elif args.benchmark == "relay":
        from cofuse.services.bench.relay import SERVICE, build_config, main
    else:
        from cofuse.services.bench.consumer import SERVICE, build_config, main
    return run_service(args, SERVICE, build_config, main)


def _usage_error(args: argparse.Namespace, error: Exception) -> int:
    print(f"cofuse bench {args.benchmark}: {error}", file=sys.stderr)
    return EXIT_USAGE


def _run_engine(args: argparse.Namespace) -> int:
    try:
        config = msgspec.convert(dict(ks=args.ks, budget_s=args.budget,
                                      json_path=None if args.json is None else str(args.json)),
                                 EngineBenchConfig)
    except (ValueError, msgspec.ValidationError) as error:
        return _usage_error(args, error)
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
        _write_json(Path(config.json_path), rows)
    return 0


def _write_json(path: Path, rows: list) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(msgspec.json.format(msgspec.json.encode(rows), indent=2) + b"\n")
    print(f"wrote {len(rows)} rows to {path}")


def _run_fuser(args: argparse.Namespace) -> int:
    from cofuse.services.bench import fuser

    try:
        config = msgspec.convert(dict(
            formations=args.formations, duration_s=args.duration, warmup_s=args.warmup,
            rate_hz=args.rate, imu_rate_hz=args.imu_rate, burst_ms=args.burst_ms,
            json_path=None if args.json is None else str(args.json)), fuser.FuserBenchConfig)
    except (ValueError, msgspec.ValidationError) as error:
        return _usage_error(args, error)
    print(f"fuser without transport: {config.rate_hz:g} Hz rounds, attitude "
          f"{config.imu_rate_hz:g} Hz, 2 MNs x 10 RNs per formation, bursts of "
          f"{config.burst_ms:g} ms; warm-up {config.warmup_s:g} s excluded, "
          f"{config.duration_s:g} s measured; CPU time per formation-update")
    print(fuser.HEADER, flush=True)
    rows = fuser.run_fuser_bench(config, lambda row: print(fuser.format_row(row), flush=True))
    if config.json_path is not None:
        _write_json(Path(config.json_path), rows)
    return 0


def _run_pipeline(args: argparse.Namespace) -> int:
    from cofuse.services.bench import pipeline

    try:
        config = msgspec.convert(dict(
            formations=args.formations, rate_hz=args.rate, imu_rate_hz=args.imu_rate,
            duration_s=args.duration, warmup_s=args.warmup, fusers=args.fusers,
            routers=args.routers, json_path=None if args.json is None else str(args.json),
            run_dir=None if args.run_dir is None else str(args.run_dir), seed=args.seed,
            transport_only=args.transport_only),
            pipeline.PipelineConfig)
    except (ValueError, msgspec.ValidationError) as error:
        return _usage_error(args, error)
    fusers = "relay(s) that fuse nothing" if config.transport_only else "fuser(s)"
    print(f"pipeline: {config.rate_hz:g} Hz rounds, attitude {config.imu_rate_hz:g} Hz, "
          f"{config.fusers} {fusers}, {config.routers} router(s); warm-up {config.warmup_s:g} s "
          f"excluded, {config.duration_s:g} s measured per K")
    print(pipeline.HEADER, flush=True)
    try:
        rows = pipeline.run_pipeline(config, lambda row: print(pipeline.format_row(row), flush=True))
    except pipeline.BenchError as error:
        print(f"cofuse bench pipeline: {error}", file=sys.stderr)
        return 1
    print(pipeline.describe_knee(rows))
    if not all(row.load_kept_up for row in rows):
        print("! the load generator fell behind its schedule (lag p99 over 10 ms; the machine "
              "had no core for it): its lag is part of those rows' latencies")
    if config.json_path is not None:
        _write_json(Path(config.json_path), rows)
    return 0


def _add_load_arguments(parser: argparse.ArgumentParser, example: str, *, imu_rate: float) -> None:
    """The load both the fuser and the pipeline benchmarks are measured under."""
    parser.add_argument("--formations", type=_ks, required=True, metavar="K[,K...]",
                        help=f"numbers of formations to measure, e.g. {example}")
    parser.add_argument("--rate", type=float, default=10.0, metavar="HZ",
                        help="beacon rounds per second of every formation (default %(default)s)")
    parser.add_argument("--imu-rate", type=float, default=imu_rate, metavar="HZ",
                        help="attitude samples per second of every MN (default %(default)s)")
