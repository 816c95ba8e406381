"""The pipeline benchmark's load generator: what `cofuse ingest` and `cofuse attitude` publish for
K moving formations, on their keys, on schedule.

For every formation of the site file (two MNs, the ten RNs of the paper-2d corridor), each beacon
round publishes one RssBatch per MN on cofuse/{site}/rss/{formation}/{gateway} — the ten RNs'
readings of its beacon and its reading of its buddy's, with the round's `beacon_seq`, as ingest
does for a coordinator — and each MN's IMU an AttitudeSample on
cofuse/{site}/attitude/{formation}/{node}, at the times of services/bench/schedule.py. Every
message's `t_ns` is its scheduled reading time on this machine's wall clock; it is published
once that time has come — the generator wakes at most every millisecond (WAKE_S) and sends
what has come due, each on its own put — and how late it went out (the lag behind schedule) is
measured.

The formations walk ellipses around the corridor's centre at about 0.5 m/s (each its own start
angle, half of them the other way round), facing where they go; the RSS is the log-distance
model's mean at each node-to-RN distance plus Gaussian noise, rounded to whole dBm as radios
report it. The fusers are given the same model (services/bench/pipeline.py writes it).
"""

from __future__ import annotations

import argparse
import array
import logging
import math
import time

import msgspec
import numpy as np

from cofuse.services.bench.schedule import Schedule, measured_window
from cofuse.shared import geometry, keys
from cofuse.shared.config import ConfigError
from cofuse.shared.full_collections import FullCollections
from cofuse.shared.messages import AttitudeSample, RssBatch, encode
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings, zenoh_settings
from cofuse.shared.site import Site, load_site

log = logging.getLogger("cofuse.bench.load")

SERVICE = "bench-load"
WALK_SPEED_MPS = 0.5
WALL_MARGIN_M = 1.0
SEQ_MODULUS = 1 << 16  # beacon_seq is a u16 on the coordinator's wire
KEPT_UP_LAG_S = 0.010
"""The generator kept up when 99 % of its messages in the measured window went out within
10 ms of their reading time: well under one beacon period, and small against the latencies it
is there to measure."""
TICK_EVERY = 1000  # an overloaded generator still publishes its Health every this many messages
WAKE_S = 0.001
"""The shortest the generator sleeps before a message that is not due yet: waking for each
message (12 000 a second at K = 300, 83 µs apart) cost it three times the CPU of its puts
(about 30 µs a message in all, 10 µs so), which it took from the fusers it measures. A message
then goes out up to about 1 ms after its reading time (a gateway's serial line delivers frames
in such clusters too), with the puts of that millisecond one after the other."""


class LoadConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    zenoh: ZenohSettings
    site: Site
    start_ns: int
    rate_hz: float
    imu_rate_hz: float
    warmup_s: float
    duration_s: float
    tail_s: float
    model: LogDistance
    report: str
    seed: int = 0
    health_period: float = 2.0

    @property
    def schedule(self) -> Schedule:
        return Schedule(self.start_ns, len(self.site.formations), self.rate_hz, self.imu_rate_hz,
                        nodes_per_formation=len(self.site.formations[0].nodes))



class LoadReport(msgspec.Struct, frozen=True):
    """What the generator writes when it ends (`--report`)."""

    published_rss: int
    published_attitude: int
    lag_p50_ms: float
    lag_p99_ms: float
    lag_max_ms: float
    kept_up: bool
    finished: bool
    """False when it was stopped before its last message."""


class Walk:
    """Where each formation's host is and where it faces, as functions of time (vectorised)."""

    def __init__(self, site: Site, start_ns: int) -> None:
        positions = np.array([rn.position for rn in site.reference_nodes], dtype=np.float64)
        low, high = positions.min(axis=0), positions.max(axis=0)
        self.centre = (low + high) / 2
        self.radii = np.maximum((high - low) / 2 - WALL_MARGIN_M, 0.5)
        a, b = self.radii
        perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
        self.omega = 2 * math.pi * WALK_SPEED_MPS / perimeter
        K = len(site.formations)
        self.angle0 = 2 * math.pi * np.arange(K) / K
        self.direction = np.where(np.arange(K) % 2 == 0, 1.0, -1.0)
        self.start_ns = start_ns

    def at(self, k: np.ndarray, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) host positions and (n,) yaw of formations k at times t_ns."""
        direction = self.direction[k]
        angle = self.angle0[k] + direction * self.omega * (t_ns - self.start_ns) / 1e9
        a, b = self.radii
        host = self.centre + np.stack([a * np.cos(angle), b * np.sin(angle)], axis=-1)
        yaw = np.arctan2(direction * b * np.cos(angle), -direction * a * np.sin(angle))
        return host, yaw


class Readings:
    """Each round's RSS of every formation, drawn from the path-loss model."""

    def __init__(self, site: Site, walk: Walk, model: LogDistance, seed: int) -> None:
        self.walk = walk
        self.model = model
        self.rn_positions = np.array([rn.position for rn in site.reference_nodes])
        self.body_offsets = np.array([f.body_offsets for f in site.formations], dtype=np.float64)
        self.rng = np.random.default_rng(seed)

    def _measure(self, d: np.ndarray) -> np.ndarray:
        rss = self.model.mean_rss(d) + self.rng.normal(0.0, self.model.sigma, d.shape)
        return np.clip(np.round(rss), -119.0, -1.0)

    def round(self, t_ns: np.ndarray) -> tuple[list, list]:
        """For every formation k at its round time t_ns[k]: (K, M, N) RN readings and, for each
        node, its readings of the formation's other nodes in formation order (K, M, M − 1), as
        nested lists."""
        host, yaw = self.walk.at(np.arange(len(t_ns)), t_ns)
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (K, 2, 2), level
        offsets = np.einsum("kab,kmb->kma", rotation, self.body_offsets)
        nodes = geometry.node_positions(host, offsets)  # (K, M, 2)
        to_rn = np.linalg.norm(nodes[:, :, None, :] - self.rn_positions[None, None], axis=-1)
        to_node = np.linalg.norm(nodes[:, :, None, :] - nodes[:, None, :, :], axis=-1)
        M = nodes.shape[1]
        others = to_node[:, ~np.eye(M, dtype=bool)].reshape(len(t_ns), M, M - 1)
        return self._measure(to_rn).tolist(), self._measure(others).tolist()


def build_config(args: argparse.Namespace) -> LoadConfig:
    site = load_site(args.site_config)
    if site.dim != 2:
        raise ConfigError(f"{args.site_config}: `dim` is {site.dim}; the load generator walks "
                          "its formations in a plane (dim = 2)")
    if not site.formations or not site.gateways:
        raise ConfigError(f"{args.site_config}: the load generator needs `$.formations` and a "
                          "gateway in `$.gateways`")
    if len({len(f.nodes) for f in site.formations}) > 1:
        raise ConfigError(f"{args.site_config}: `$.formations` differ in their number of nodes; "
                          "the load generator draws every formation's round at once")
    try:
        model = load_model(args.model)
    except RecordingError as exc:
        raise ConfigError(str(exc)) from None
    if model.kind != "log" or model.rx_offsets or model.tx_offsets:
        raise ConfigError(f"{args.model}: the load generator draws readings from a log-distance "
                          "model without per-node offsets (`kind` \"log\", no `rx_offsets` or "
                          "`tx_offsets`)")
    for flag, value in (("--rate", args.rate), ("--imu-rate", args.imu_rate),
                        ("--duration", args.duration)):
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{flag} must be a number > 0, got {value}")
    for flag, value in (("--warmup", args.warmup), ("--tail", args.tail)):
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"{flag} must be a number >= 0, got {value}")
    return LoadConfig(zenoh=zenoh_settings(args), site=site, start_ns=args.start_ns,
                      rate_hz=args.rate, imu_rate_hz=args.imu_rate, warmup_s=args.warmup,
                      duration_s=args.duration, tail_s=args.tail,
                      model=LogDistance(A=model.A, n=model.n, sigma=model.sigma, d0=model.d0),
                      report=str(args.report), seed=args.seed, health_period=args.health_period)


def main(config: LoadConfig) -> int:
    counters = Counters(["published_rss", "published_attitude"])
    site = config.site
    with ServiceRuntime(config.zenoh, site.site, SERVICE, "main", counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        generator = Generator(config, runtime)
        log.info("publishing %d formations at %g Hz, attitude at %g Hz, from %d",
                 len(site.formations), config.rate_hz, config.imu_rate_hz, config.start_ns)
        report = generator.run()
    with open(config.report, "wb") as out:
        out.write(msgspec.json.encode(report))
    log.info("published %d RSS batches and %d attitude samples; lag p99 %.2f ms",
             report.published_rss, report.published_attitude, report.lag_p99_ms)
    return 0


class Generator:
    """The publishing loop: two streams of events in time order — RSS rounds (formation k of
    round r at `round_time_ns(k, r)`, increasing in k) and attitude sweeps (every node once per
    IMU period, in phase order) — merged, each message sent once its time has come."""

    def __init__(self, config: LoadConfig, runtime: ServiceRuntime) -> None:
        site = config.site
        self.config = config
        self.runtime = runtime
        self.schedule = schedule = config.schedule
        self.K, self.M = schedule.formations, schedule.nodes_per_formation
        self.walk = Walk(site, config.start_ns)
        self.readings = Readings(site, self.walk, config.model, config.seed)
        session = runtime.session
        gateway = site.gateways[0].name
        rn_names = [rn.name for rn in site.reference_nodes]
        self.rss_pub = [session.declare_publisher(keys.rss(site.site, f.name, gateway))
                        for f in site.formations]
        self.attitude_pub = [session.declare_publisher(keys.attitude(site.site, f.name, node))
                             for f in site.formations for node in f.nodes]
        # One message per MN, validated once here; each round then sets only what changes (its
        # time, beacon_seq and readings, finite and of the right lengths by construction):
        # validating 40 000 messages a second would make the generator the bottleneck.
        self.batches = [[RssBatch(t_ns=0, gateway=gateway, formation=f.name, node=node,
                                  beacon_seq=0, rn=rn_names, rss_dbm=[-50.0] * len(rn_names),
                                  peer=[other for other in f.nodes if other != node],
                                  peer_rss_dbm=[-50.0] * (self.M - 1))
                         for node in f.nodes] for f in site.formations]
        self.samples = [AttitudeSample(t_ns=0, formation=f.name, node=node, roll=0.0, pitch=0.0,
                                       yaw=0.0)
                        for f in site.formations for node in f.nodes]
        self.attitude_order = np.argsort(schedule.attitude_phase_ns.ravel(), kind="stable")
        # Drawing a round of every formation takes milliseconds at K = 1000: the next round is
        # drawn while the generator waits for a message's time, not when its first one is due.
        self.rounds: dict[int, tuple[list, list]] = {}
        self.drawn = -1

    def _draw(self, r: int) -> None:
        while self.drawn < r:
            self.drawn += 1
            times = self.schedule.round_time_ns(np.arange(self.K), self.drawn)
            self.rounds[self.drawn] = self.readings.round(times)

    def _sweep(self, s: int) -> tuple[list[int], list[int], list[float]]:
        """Sweep s of the attitude stream: times, node indices and yaw, in time order."""
        order = self.attitude_order
        times = self.schedule.attitude_time_ns(s).ravel()[order]
        yaw = self.walk.at(order // self.M, times)[1]
        return times.tolist(), order.tolist(), yaw.tolist()

    def run(self) -> LoadReport:
        config, runtime, K, M = self.config, self.runtime, self.K, self.M
        end_ns = config.start_ns + round((config.warmup_s + config.duration_s + config.tail_s)
                                         * 1e9)
        window_begin, window_end = measured_window(config.start_ns, config.warmup_s,
                                                   config.duration_s)
        lags = array.array("q")  # ns, one per message of the window: 8 bytes each
        rss_pub, attitude_pub, batches, samples = (self.rss_pub, self.attitude_pub,
                                                   self.batches, self.samples)
        encode_message = encode
        clock = time.time_ns
        r = s = k = i = 0
        rss_times = self.schedule.round_time_ns(np.arange(K), 0).tolist()
        z: list = []
        z_peer: list = []
        attitude_times, attitude_nodes, yaw = self._sweep(0)
        sent = sent_rss = sent_attitude = 0
        finished = False
        # Its full collections paused it for up to 30 ms, 8 times in 30 s at K = 500: every
        # message of the pause then went out late (shared/full_collections.py).
        collections = FullCollections()
        while True:
            t_rss, t_attitude = rss_times[k], attitude_times[i]
            t = min(t_rss, t_attitude)
            if t >= end_ns:
                finished = True
                break
            if t > clock():
                if self.drawn <= r:  # idle: draw the next round now
                    self._draw(r + 1)
                    continue
                self._count(sent_rss, sent_attitude)
                runtime.tick()
                if runtime.wait(max((t - clock()) / 1e9, WAKE_S)):
                    break
                continue
            if t_rss <= t_attitude:
                if k == 0:
                    self._draw(r)
                    z, z_peer = self.rounds.pop(r)
                seq = r % SEQ_MODULUS
                for m, batch in enumerate(batches[k]):
                    batch.t_ns, batch.beacon_seq = t, seq
                    batch.rss_dbm, batch.peer_rss_dbm = z[k][m], z_peer[k][m]
                    rss_pub[k].put(encode_message(batch))
                sent_rss += M
                k += 1
                if k == K:
                    r, k = r + 1, 0
                    rss_times = self.schedule.round_time_ns(np.arange(K), r).tolist()
            else:
                j = attitude_nodes[i]
                sample = samples[j]
                sample.t_ns, sample.yaw = t, yaw[i]
                attitude_pub[j].put(encode_message(sample))
                sent_attitude += 1
                i += 1
                if i == K * M:
                    s, i = s + 1, 0
                    attitude_times, attitude_nodes, yaw = self._sweep(s)
            if window_begin <= t < window_end:
                lags.append(clock() - t)
            sent += 1
            if sent % TICK_EVERY == 0:
                if runtime.stopping:
                    break
                self._count(sent_rss, sent_attitude)
                runtime.tick()
                collections.tick(time.monotonic())
        self._count(sent_rss, sent_attitude)
        lag_ms = np.asarray(lags, dtype=np.float64) / 1e6 if lags else np.zeros(1)
        p99 = float(np.percentile(lag_ms, 99))
        return LoadReport(published_rss=sent_rss, published_attitude=sent_attitude,
                          lag_p50_ms=float(np.percentile(lag_ms, 50)), lag_p99_ms=p99,
                          lag_max_ms=float(lag_ms.max()), kept_up=p99 <= KEPT_UP_LAG_S * 1e3,
                          finished=finished)

    def _count(self, rss: int, attitude: int) -> None:
        counters = self.runtime.counters
        counters.set("published_rss", rss)
        counters.set("published_attitude", attitude)
