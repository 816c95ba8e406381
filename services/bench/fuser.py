"""Benchmark of the fuser's own work, without any transport: the CPU time `Fuser.take` spends per
formation-update on the message stream of `cofuse bench pipeline`'s load generator.

The stream is what services/bench/load.py publishes for K two-node formations walking the
paper-2d corridor (one RssBatch per MN per round with its ten RN readings and its buddy's, each
MN's attitude at the IMU rate, at the times of services/bench/schedule.py), encoded as on the
wire. It is fed to one Fuser in bursts of `burst` of message time, as the live fuser's loop
drains its inbox, each burst followed by `release_due`. A formation-update is one estimate out;
its cost covers everything between the payload bytes and the Estimate: decoding, grouping, the
attitude lookup, the batched EKF and building the Estimate (not encoding or publishing it). The
warm-up — every track's start from a multilateration fix — is fed first and left out of the
figure, which is CPU time (time.process_time) over the measured part divided by the estimates
it gave.

The ratio compares it with the batched engine's predict + update alone at the same K (`cofuse
bench engine`): what the fuser pays on top of the filter maths.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np

from cofuse.services.bench.load import SEQ_MODULUS, Readings, Walk
from cofuse.services.bench.pipeline import write_inputs
from cofuse.services.bench.schedule import Schedule
from cofuse.shared.messages import AttitudeSample, RssBatch, encode
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.service import Counters
from cofuse.shared.site import Site
from cofuse.shared.tracking.settings import TrackingSettings

START_NS = 1_700_000_000_000_000_000
ENGINE_BUDGET_S = 0.5


class FuserBenchConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    formations: tuple[int, ...]
    duration_s: float = 5.0
    warmup_s: float = 2.0
    rate_hz: float = 10.0
    imu_rate_hz: float = 10.0
    burst_ms: float = 10.0
    """The live fuser's passes are at least 10 ms apart (services/fuse/cli.py, PASS_S)."""
    json_path: str | None = None

    def __post_init__(self) -> None:
        if not self.formations or min(self.formations) < 1:
            raise ValueError(f"every K must be at least 1, got {list(self.formations)}")
        for name in ("duration_s", "rate_hz", "imu_rate_hz", "burst_ms"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.warmup_s >= 1.0 / self.rate_hz:
            raise ValueError(f"the warm-up must cover a round (1/rate), got {self.warmup_s} s")


class FuserRow(msgspec.Struct, frozen=True):
    formations: int
    rate_hz: float
    imu_rate_hz: float
    messages: int
    """Messages fed in the measured part."""
    updates: int
    """Estimates the measured part gave."""
    fuser_us_per_update: float
    engine_us_per_update: float
    """The batched engine's predict + update per formation at the same K."""
    ratio: float


HEADER = (f"{'K':>6}  {'messages':>9}  {'updates':>8}  {'fuser µs/update':>15}  "
          f"{'engine µs':>9}  {'ratio':>7}")


def format_row(row: FuserRow) -> str:
    return (f"{row.formations:>6}  {row.messages:>9}  {row.updates:>8}  "
            f"{row.fuser_us_per_update:>15.1f}  {row.engine_us_per_update:>9.2f}  "
            f"{row.ratio:>6.1f}×")


def message_stream(site: Site, model: LogDistance, schedule: Schedule, seconds: float
                   ) -> list[tuple[int, str, bytes]]:
    """(t_ns, "rss" | "attitude", payload) of `seconds` of the load generator's traffic, in
    time order."""
    K = len(site.formations)
    walk = Walk(site, schedule.start_ns)
    readings = Readings(site, walk, model, 0)
    gateway = site.gateways[0].name
    rn = [r.name for r in site.reference_nodes]
    items: list[tuple[int, str, bytes]] = []
    for r in range(int(seconds * schedule.rate_hz)):
        t = schedule.round_time_ns(np.arange(K), r)
        z, z_peer = readings.round(t)
        for k, formation in enumerate(site.formations):
            for m, node in enumerate(formation.nodes):
                batch = RssBatch(t_ns=int(t[k]), gateway=gateway, formation=formation.name,
                                 node=node, beacon_seq=r % SEQ_MODULUS, rn=rn, rss_dbm=z[k][m],
                                 peer=[o for o in formation.nodes if o != node],
                                 peer_rss_dbm=z_peer[k][m])
                items.append((int(t[k]), "rss", encode(batch)))
    M = schedule.nodes_per_formation
    for s in range(int(seconds * schedule.imu_rate_hz)):
        t = schedule.attitude_time_ns(s).ravel()
        j = np.arange(K * M)
        yaw = walk.at(j // M, t)[1]
        for i in j.tolist():
            formation = site.formations[i // M]
            sample = AttitudeSample(t_ns=int(t[i]), formation=formation.name,
                                    node=formation.nodes[i % M], roll=0.0, pitch=0.0,
                                    yaw=float(yaw[i]))
            items.append((int(t[i]), "attitude", encode(sample)))
    items.sort(key=lambda item: item[0])
    return items


def _bursts(items: list[tuple[int, str, bytes]], burst_ns: int
            ) -> Iterator[tuple[float, list[tuple[str, bytes]]]]:
    """(now in s of message time, the burst's items) of consecutive `burst_ns` of the stream."""
    i = 0
    while i < len(items):
        end = items[i][0] + burst_ns
        j = i
        while j < len(items) and items[j][0] < end:
            j += 1
        yield (items[j - 1][0] - START_NS) * 1e-9, [(kind, p) for _, kind, p in items[i:j]]
        i = j


def measure(config: FuserBenchConfig, K: int, work_dir: Path) -> FuserRow:
    from cofuse.services.bench.engine import benchmark_engine
    from cofuse.services.fuse.cli import COUNTERS
    from cofuse.services.fuse.fusion import Fuser

    _, model_file, site = write_inputs(K, work_dir / f"K{K}")
    model = load_model(model_file)
    schedule = Schedule(START_NS, K, config.rate_hz, config.imu_rate_hz, nodes_per_formation=2)
    path_loss = LogDistance(A=model.A, n=model.n, sigma=model.sigma, d0=model.d0)
    items = message_stream(site, path_loss, schedule, config.warmup_s + config.duration_s)
    split = START_NS + round(config.warmup_s * 1e9)
    warmup = [item for item in items if item[0] < split]
    measured = [item for item in items if item[0] >= split]
    fuser = Fuser(site, site.formations, TrackingSettings(), model, Counters(COUNTERS))
    burst_ns = round(config.burst_ms * 1e6)

    def feed(part: list[tuple[int, str, bytes]]) -> int:
        estimates = 0
        for now, burst in _bursts(part, burst_ns):
            estimates += len(fuser.take(burst, now))
            estimates += len(fuser.release_due(now))
        return estimates

    feed(warmup)
    started = time.process_time()
    updates = feed(measured)
    cpu_s = time.process_time() - started
    fuser_us = cpu_s / max(updates, 1) * 1e6
    engine_us = benchmark_engine((K,), ENGINE_BUDGET_S)[0].batched_us
    return FuserRow(formations=K, rate_hz=config.rate_hz, imu_rate_hz=config.imu_rate_hz,
                    messages=len(measured), updates=updates, fuser_us_per_update=fuser_us,
                    engine_us_per_update=engine_us, ratio=fuser_us / engine_us)


def run_fuser_bench(config: FuserBenchConfig, report: Callable[[FuserRow], None] | None = None
                    ) -> list[FuserRow]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="cofuse-bench-fuser-") as work_dir:
        for K in config.formations:
            row = measure(config, K, Path(work_dir))
            rows.append(row)
            if report is not None:
                report(row)
    return rows
