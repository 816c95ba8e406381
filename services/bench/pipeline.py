"""`cofuse bench pipeline`: the live pipeline under a generated load, as separate OS processes on
this machine (loopback only), measured from outside.

For each K it writes a site file of K two-node formations in the paper-2d corridor and a pinned
log-distance model, then starts

- the router(s): `cofuse router`; with `--routers 2` a second one connected to the first (Zenoh's
  own router-to-router routing), the load generator on the first, fusers and consumer on the
  second;
- F fusers: `cofuse fuse --model FILE`, each with its own `--instance`, sharing the formations
  by rendezvous hashing over their liveliness tokens;
- the consumer: `cofuse bench consume` (services/bench/consumer.py), subscribed to every estimate;
- the load generator: `cofuse bench load` (services/bench/load.py), once every other process
  has published its first Health (a fuser does so from its main loop, once it can fuse).

The generator runs a warm-up (excluded from every figure: the first rounds start tracks, the
routes settle), the measured window and a short tail (so the window's last rounds get their
bracketing attitude samples); after a grace period for estimates still in flight the consumer
and then the others are stopped by PID, and the benchmark's own Zenoh session takes the Health
each fuser publishes as it stops (all it received). An estimate of the window that arrives more
than TAIL_S + GRACE_S = 3 s after the window's end counts as lost.
While it runs, each process's CPU time and resident memory are sampled with psutil, and the
consumer keeps every Health of the fusers (their queue over the run); the figures are computed by
services/bench/stats.py. Each run directory keeps `processes.json`, every process's command
line (which router each connects to).
"""

from __future__ import annotations

import logging
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import psutil

from cofuse.services.bench import stats
from cofuse.services.bench.consumer import Arrivals, HealthNote
from cofuse.services.bench.load import LoadReport
from cofuse.services.bench.schedule import Schedule, measured_window
from cofuse.services.up.plan import ProcessSpec, generated_site
from cofuse.services.up.supervisor import LOCALHOST, Child, Supervisor, accepts, free_port
from cofuse.shared import keys
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import Health, MessageError, decode
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording.model_file import ModelFile, format_model
from cofuse.shared.scenarios import load_scenario
from cofuse.shared.service import Counters, ZenohSettings, open_session
from cofuse.shared.site import Site, write_site

log = logging.getLogger("cofuse.bench.pipeline")

SCENARIO = "paper-2d"  # 10 RNs, formations of 2 MNs: the shape of `cofuse bench engine`
MAX_FORMATIONS = 3000  # the generated site's address plan (services/up/plan.py)
ROUTERS = ("a", "b")
HEALTH_PERIOD_S = 1.0
READY_TIMEOUT_S = 120.0  # a fuser of 1000 formations builds its tracks on a busy 2-core machine
# From starting the generator to its first message: it imports and joins (about 1.5 s on a busy
# machine), then declares three publishers per formation (about 0.5 ms each).
LOAD_LEAD_S = 3.0
LOAD_LEAD_PER_FORMATION_S = 0.002
TAIL_S = 1.0
GRACE_S = 2.0
OVERRUN_S = 30.0  # a generator this far behind its schedule is stopped: the run is not usable
SAMPLE_S = 0.2  # how often CPU and memory are read
STOP_TIMEOUT_S = 15.0
FINAL_HEALTH_S = 5.0  # for a stopped fuser's last Health to come through the router
# Process stop order: the consumer stops before the fusers, so estimates a stopping fuser
# flushes long after their time are not counted as delivered.
STAGE_LOAD, STAGE_CONSUMER, STAGE_FUSERS, STAGE_ROUTERS = range(4)

Positive = Annotated[float, msgspec.Meta(gt=0)]


class PipelineConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    formations: Annotated[tuple[Annotated[int, msgspec.Meta(ge=1, le=MAX_FORMATIONS)], ...],
                          msgspec.Meta(min_length=1)]
    rate_hz: Positive = 10.0
    imu_rate_hz: Positive = 20.0
    duration_s: Positive = 30.0
    warmup_s: Annotated[float, msgspec.Meta(ge=0)] = 3.0
    fusers: Annotated[int, msgspec.Meta(ge=1)] = 1
    routers: Literal[1, 2] = 1
    json_path: str | None = None
    run_dir: str | None = None
    """Where each run's site, model, logs and records go (kept); None: a temporary directory."""
    seed: int = 0
    transport_only: bool = False
    """Relays that fuse nothing in place of the fusers (services/bench/relay.py)."""

    def __post_init__(self) -> None:
        if self.fusers > min(self.formations):
            raise ValueError(f"--fusers {self.fusers} is more than the smallest K "
                             f"({min(self.formations)}): some fuser would have nothing to fuse")
        if self.duration_s * self.rate_hz < 1:
            raise ValueError(f"--duration {self.duration_s:g} s is shorter than one beacon "
                             f"period at {self.rate_hz:g} Hz")


class BenchError(Exception):
    """A run that could not be measured (a process died or never became ready)."""


def run_pipeline(config: PipelineConfig, report: Callable[[stats.PipelineRow], None]
                 ) -> list[stats.PipelineRow]:
    """Measure every K of the config in turn (fresh processes each); `report` sees each row."""
    base = (Path(config.run_dir) if config.run_dir
            else Path(tempfile.mkdtemp(prefix="cofuse-bench-"))).resolve()
    rows = []
    try:
        for K in config.formations:
            row = measure(config, K, base / f"K{K}")
            rows.append(row)
            report(row)
    finally:
        if config.run_dir is None:
            shutil.rmtree(base, ignore_errors=True)
    return rows


def write_inputs(K: int, run_dir: Path) -> tuple[Path, Path, Site]:
    """The site file of K formations and the pinned model: (site file, model file, site)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    site = generated_site(load_scenario(SCENARIO), K)
    site_file = run_dir / "site.toml"
    write_site(site, site_file, comment=f"Generated by `cofuse bench pipeline`: {K} formations.")
    model = ModelFile(t_ns=0, kind="log", A=PAPER_LOG.A, n=PAPER_LOG.n, sigma=PAPER_LOG.sigma,
                      d0=PAPER_LOG.d0, n_samples=0, residual_sigma=PAPER_LOG.sigma,
                      fitted_at_ns=0)
    model_file = run_dir / "model.json"
    model_file.write_text(format_model(model) + "\n")
    return site_file, model_file, site


def measure(config: PipelineConfig, K: int, run_dir: Path) -> stats.PipelineRow:
    site_file, model_file, site_config = write_inputs(K, run_dir)
    site = site_config.site
    supervisor = Supervisor(run_dir / "logs")
    common = ("--site-config", str(site_file), "--health-period", f"{HEALTH_PERIOD_S:g}")
    try:
        endpoints = _start_routers(supervisor, config.routers, common)
        load_side, fuser_side = endpoints[0], endpoints[-1]
        arrivals_file = run_dir / "arrivals.msgpack"
        consumer = supervisor.start(ProcessSpec(
            "bench-consumer/main", ("bench", "consume", "--out", str(arrivals_file),
                                    "--connect", fuser_side, *common), STAGE_CONSUMER))
        # The fusers share the site's formations by rendezvous hashing over their liveliness
        # tokens (services/fuse/shards.py); the warm-up covers them finding each other.
        names = [f"f{i}" for i in range(config.fusers)]
        fuser = (("bench", "relay", "--instances", ",".join(names)) if config.transport_only
                 else ("fuse", "--model", str(model_file)))
        fusers = [supervisor.start(ProcessSpec(
            f"fuse/{name}", (*fuser, "--instance", name, "--connect", fuser_side, *common),
            STAGE_FUSERS)) for name in names]
        expected = {child.name for child in (consumer, *fusers)}
        if config.routers == 2:
            expected.add(f"router/{ROUTERS[0]}")  # its Health reaching the second router
        with open_session(ZenohSettings(mode="client", connect=(fuser_side,)),
                          threading.Event()) as session:
            wait_ready(session, site, expected, supervisor)
            start_ns = time.time_ns() + round((LOAD_LEAD_S + K * LOAD_LEAD_PER_FORMATION_S) * 1e9)
            report_file = run_dir / "load.json"
            load = supervisor.start(ProcessSpec(
                "bench-load/main", ("bench", "load", "--start-ns", str(start_ns),
                                    "--rate", f"{config.rate_hz:g}",
                                    "--imu-rate", f"{config.imu_rate_hz:g}",
                                    "--warmup", f"{config.warmup_s:g}",
                                    "--duration", f"{config.duration_s:g}",
                                    "--tail", f"{TAIL_S:g}", "--model", str(model_file),
                                    "--report", str(report_file), "--seed", str(config.seed),
                                    "--connect", load_side, *common),
                STAGE_LOAD))
            (run_dir / "processes.json").write_bytes(msgspec.json.encode(
                {child.name: child.spec.args for child in supervisor.children}))
            schedule = Schedule(start_ns, K, config.rate_hz, config.imu_rate_hz)
            window = measured_window(start_ns, config.warmup_s, config.duration_s)
            usage = watch_usage(supervisor, load, window,
                                stop_ns=window[1] + round((TAIL_S + OVERRUN_S) * 1e9))
            _sleep_watching(supervisor, GRACE_S, exempt=load)
            final_health = stop_for_final_health(session, site, supervisor, fusers)
    finally:
        supervisor.stop(STOP_TIMEOUT_S)
    load_report = msgspec.json.decode(report_file.read_bytes(), type=LoadReport)
    notes = msgspec.msgpack.decode(arrivals_file.read_bytes(), type=Arrivals)
    if not load_report.finished:
        raise BenchError(f"the load generator was stopped before its end (see {load.log_path})")
    index = {f.name: k for k, f in enumerate(site_config.formations)}
    arrival = stats.Arrival(formation=stats.formation_indices(notes.formation, index),
                            t_ns=notes.t_ns, received_ns=notes.received_ns,
                            readings=notes.readings)
    # Every node of a formation hears every RN in the generated corridor (services/bench/load.py).
    readings_per_round = len(site_config.formations[0].nodes) * len(site_config.reference_nodes)
    return stats.summarize(schedule, window, arrival, usage, notes.fuser_health, final_health,
                           fusers=[child.name for child in fusers], routers=config.routers,
                           warmup_s=config.warmup_s, readings_per_round=readings_per_round,
                           consumer_dropped=notes.dropped,
                           rss_published=load_report.published_rss,
                           attitude_published=load_report.published_attitude,
                           load_lag_p99_ms=load_report.lag_p99_ms,
                           load_lag_max_ms=load_report.lag_max_ms,
                           load_kept_up=load_report.kept_up,
                           transport_only=config.transport_only)


def _start_routers(supervisor: Supervisor, count: int, common: tuple[str, ...]) -> list[str]:
    endpoints: list[str] = []
    for name in ROUTERS[:count]:
        port = free_port()
        endpoint = f"tcp/{LOCALHOST}:{port}"
        upstream = ("--connect", endpoints[0]) if endpoints else ()
        child = supervisor.start(ProcessSpec(
            f"router/{name}", ("router", "--instance", name, "--listen", endpoint, *upstream,
                               *common), STAGE_ROUTERS))
        deadline = time.monotonic() + READY_TIMEOUT_S
        while not accepts(port):
            _check_alive(supervisor)
            if time.monotonic() > deadline:
                raise BenchError(f"{child.name} does not listen on {endpoint}:\n{child.tail()}")
            time.sleep(0.05)
        endpoints.append(endpoint)
    return endpoints


def wait_ready(session, site: str, expected: set[str], supervisor: Supervisor) -> None:
    """Wait until every process named in `expected` ("service/instance") has published Health,
    as seen from `session`'s router."""
    inbox: Inbox = Inbox(Counters(), capacity=10_000)
    seen: set[str] = set()
    subscriber = session.declare_subscriber(keys.health(site),
                                            lambda sample: inbox.offer_payload(None, sample))
    deadline = time.monotonic() + READY_TIMEOUT_S
    try:
        while not expected <= seen:
            _check_alive(supervisor)
            if time.monotonic() > deadline:
                raise BenchError(f"no Health within {READY_TIMEOUT_S:g} s from "
                                 f"{', '.join(sorted(expected - seen))}")
            for _, payload in inbox.take(1000, timeout=0.1):
                try:
                    health = decode(Health, payload)
                except MessageError:
                    continue
                seen.add(f"{health.service}/{health.instance}")
    finally:
        subscriber.undeclare()


def stop_for_final_health(session, site: str, supervisor: Supervisor, fusers: list[Child]
                          ) -> dict[str, HealthNote]:
    """Stop the generator, the consumer and then the fusers; each fuser's last Health, the one
    it publishes as it stops, once its inbox is drained: all it received, by the end. (The
    consumer, stopped first so that late estimates do not count, cannot see it.) A fuser whose
    last Health does not come within FINAL_HEALTH_S is left out."""
    inbox: Inbox = Inbox(Counters(), capacity=10_000)
    subscriber = session.declare_subscriber(keys.health(site, "fuse"),
                                            lambda sample: inbox.offer_payload(None, sample))
    final: dict[str, HealthNote] = {}
    try:
        supervisor.stop(STOP_TIMEOUT_S, stages=(STAGE_LOAD, STAGE_CONSUMER))
        stopping_ns = time.time_ns()
        supervisor.stop(STOP_TIMEOUT_S, stages=(STAGE_FUSERS,))
        # A fuser's Health arrives in order (one key each): the last is its stop's.
        deadline = time.monotonic() + FINAL_HEALTH_S
        names = {child.name for child in fusers}
        while time.monotonic() < deadline and not all(
                name in final and final[name].t_ns >= stopping_ns for name in names):
            for _, payload in inbox.take(1000, timeout=0.1):
                try:
                    note = HealthNote.of(decode(Health, payload))
                except MessageError:
                    continue
                final[note.process] = note
    finally:
        subscriber.undeclare()
    final = {name: note for name, note in final.items() if note.t_ns >= stopping_ns}
    for name in sorted(names - set(final)):
        log.warning("no Health from %s as it stopped: its counts are those of the last Health "
                    "the consumer saw", name)
    return final


def watch_usage(supervisor: Supervisor, load: Child, window_ns: tuple[int, int], stop_ns: int
                ) -> stats.Usage:
    """Sample every process's CPU time and memory until the load generator exits (it is told
    to stop at `stop_ns` if it has not by then): CPU seconds over the window, memory when it
    began and its peak from then until the generator's end (an overloaded fuser's queue goes on
    growing in the tail)."""
    processes = {child.name: psutil.Process(child.process.pid) for child in supervisor.children}
    begin_ns, end_ns = window_ns
    cpu_begin: dict[str, float] | None = None
    cpu_end: dict[str, float] | None = None
    wall_begin = wall_end = 0.0
    after_warmup: dict[str, float] = {}
    peak: dict[str, float] = {}
    told_to_stop = False
    while load.poll() is None:
        _check_alive(supervisor, exempt=load)
        now = time.time_ns()
        if now >= stop_ns:
            if told_to_stop:
                raise BenchError(f"the load generator did not stop on SIGTERM:\n{load.tail()}")
            log.warning("the load generator is %.0f s behind its schedule; stopping it", OVERRUN_S)
            load.process.send_signal(signal.SIGTERM)
            told_to_stop, stop_ns = True, now + round(STOP_TIMEOUT_S * 1e9)
        if now >= begin_ns and cpu_begin is None:
            wall_begin, cpu_begin = time.monotonic(), _cpu(processes)
            after_warmup = _memory(processes)
            peak = dict(after_warmup)
        elif cpu_begin is not None:
            for name, mb in _memory(processes).items():
                peak[name] = max(peak[name], mb)
            if now >= end_ns and cpu_end is None:
                wall_end, cpu_end = time.monotonic(), _cpu(processes)
        time.sleep(SAMPLE_S)
    if load.poll() != 0:
        raise BenchError(f"the load generator exited with code {load.poll()}:\n{load.tail()}")
    if cpu_begin is None or cpu_end is None:
        raise BenchError("the load generator ended before the end of the measured window")
    return stats.Usage(wall_s=wall_end - wall_begin,
                       cpu_s={name: cpu_end[name] - cpu_begin[name] for name in processes},
                       memory_after_warmup_mb=after_warmup, memory_peak_mb=peak)


def _cpu(processes: dict[str, psutil.Process]) -> dict[str, float]:
    times = {name: process.cpu_times() for name, process in processes.items()}
    return {name: t.user + t.system for name, t in times.items()}


def _memory(processes: dict[str, psutil.Process]) -> dict[str, float]:
    return {name: process.memory_info().rss / 2**20 for name, process in processes.items()}


def _check_alive(supervisor: Supervisor, exempt: Child | None = None) -> None:
    # The benchmark never restarts a process (it never calls `tend`): one that died ends it.
    dead = [child for child in supervisor.children
            if child is not exempt and child.poll() is not None]
    if dead:
        child = dead[0]
        raise BenchError(f"{child.name} (pid {child.process.pid}) exited with code "
                         f"{child.exit_code}; the end of its log {child.log_path}:\n{child.tail()}")


def _sleep_watching(supervisor: Supervisor, seconds: float, exempt: Child) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        _check_alive(supervisor, exempt=exempt)
        time.sleep(min(SAMPLE_S, max(0.0, deadline - time.monotonic())))


def format_row(row: stats.PipelineRow) -> str:
    """The row's line of the table, then in words where rounds were lost and what the fusers'
    Health showed before their first drop."""
    fusers_cpu = sum(v for name, v in row.cpu_fraction.items() if name.startswith("fuse/"))
    fuser_memory = [(row.memory_after_warmup_mb[n], row.memory_peak_mb[n])
                    for n in row.memory_peak_mb if n.startswith("fuse/")]
    memory = ", ".join(f"{a:.0f}→{p:.0f}" for a, p in fuser_memory)
    line = (f"{row.formations:>6} {row.offered_per_s:>9.1f} {row.delivered_per_s:>9.1f} "
            f"{row.lost_fraction:>7.2%} {row.fuser_inbox_full:>8} {row.latency_p50_ms:>7.1f} "
            f"{row.latency_p99_ms:>7.1f} {row.latency_max_ms:>8.1f} "
            f"{row.attitude_wait_p99_ms:>8.1f} {row.processing_p99_ms:>8.1f} "
            f"{row.queue_age_peak_s:>7.2f} {fusers_cpu:>6.2f} {row.fuser_us_per_update:>8.1f} "
            f"{row.load_lag_p99_ms:>7.2f}{'' if row.load_kept_up else '!'}  {memory}")
    return "\n".join([line, *(NOTE + text for text in describe_loss(row) + describe_warnings(row))])


HEADER = (f"{'K':>6} {'offered/s':>9} {'deliv/s':>9} {'lost':>7} {'dropped':>8} {'p50 ms':>7} "
          f"{'p99 ms':>7} {'max ms':>8} {'att p99':>8} {'proc p99':>8} {'qage s':>7} "
          f"{'fuseCPU':>6} {'µs/upd':>8} {'lag p99':>7}  fuser MB (after warm-up→peak)")
NOTE = "       "


def describe_loss(row: stats.PipelineRow) -> list[str]:
    """Where the row's rounds and messages were lost, in words (nothing when nothing was)."""
    offered = round(row.offered_per_s * row.duration_s)
    lost = offered - round(row.delivered_per_s * row.duration_s)
    published = row.rss_published + row.attitude_published
    on_the_way, dropped, queued = (row.lost_on_the_way, row.fuser_inbox_full,
                                   row.fuser_queued_at_end)
    estimates_lost = row.estimates_lost_on_the_way
    if lost == 0 and on_the_way == dropped == estimates_lost == row.consumer_dropped == 0:
        return []
    lines = [f"Lost {lost} of the window's {offered} rounds"
             + (f" ({row.incomplete_rounds} of them came with a node's readings missing)"
                if row.incomplete_rounds else "") + "."]
    most, place = max([
        (on_the_way, "on the way to the fusers"),
        (dropped, "in the fusers' inboxes (full)"),
        (queued, "still queued in the fusers' inboxes when the run ended (too late)"),
        (estimates_lost, "on the way from the fusers to the consumer"),
        (row.consumer_dropped, "in the consumer's inbox (full)")],
        key=lambda count_place: count_place[0])
    # The message counts cover the whole run (warm-up and tail included), not only the window.
    where = (f"Over the whole run the loss was mostly {place}." if most > 0 else
             "Over the whole run no message or estimate was lost or dropped: the rounds were not "
             "fused (see the fusers' counters) or their estimates came after the grace period.")
    lines.append(f"{where} Of the {published} messages published (RSS and attitude), "
                 + (f"{on_the_way} ({on_the_way / published:.1%}) never reached a fuser "
                    f"(Zenoh drops a put it cannot queue, and nothing counts it)"
                    if on_the_way >= 0 else
                    f"the fusers received {-on_the_way} more than were published (a formation "
                    f"subscribed by two fusers at once)")
                 + f"; the fusers' inboxes dropped {dropped} and still held {queued} at the end;"
                 f" of the {row.estimates_published} estimates they published, at least "
                 f"{estimates_lost} never reached the consumer"
                 + (f", whose inbox dropped {row.consumer_dropped}" if row.consumer_dropped
                    else "") + ".")
    return lines


def describe_warnings(row: stats.PipelineRow) -> list[str]:
    """What the fusers' Health showed before the first drop of each and before the run's first
    lost round: the warning an operator had."""
    lines = []
    for name, health in row.fuser_health.items():
        if health.first_drop_s is not None:
            lines.append(f"{name} first dropped by {health.first_drop_s:.1f} s into the window"
                         + (f"; its Health before it showed {_levels(health.before_drop)}"
                            if health.before_drop else "; it had published no Health before"))
    if row.first_loss_s is not None:
        lines.append(f"The first lost round was read {row.first_loss_s:.1f} s into the window.")
        lines += [f"{name}'s Health before it showed {_levels(health.before_loss)}"
                  for name, health in row.fuser_health.items() if health.before_loss]
    return lines


def _levels(levels: list[stats.HealthLevel]) -> str:
    depth = ", ".join(f"{h.depth:.0f}" for h in levels)
    ages = ", ".join(f"{h.oldest_age_s:.2f}" for h in levels)
    p99 = ", ".join(f"{h.latency_p99_ms:.0f}" for h in levels)
    return f"inbox depth {depth}; oldest queued {ages} s; latency p99 {p99} ms"


def describe_knee(rows: list[stats.PipelineRow]) -> str:
    best = stats.knee(rows)
    bound = f"nothing lost and processing p99 <= {stats.MAX_PROCESSING_P99_MS:g} ms"
    if best is None:
        return f"knee: none of the K measured has {bound}"
    return f"knee: K = {best} (the largest K measured with {bound})"
