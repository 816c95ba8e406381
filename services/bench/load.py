"""The pipeline benchmark's load generator: what `cofuse ingest` and `cofuse attitude` publish for
K moving formations, on their keys, on schedule.

For every formation of the site file (two MNs, the ten RNs of the paper-2d corridor), each beacon
round publishes one RssBatch per MN on cofuse/{site}/rss/{formation}/{gateway} — the ten RNs'
readings of its beacon and its reading of its buddy's, with the round's `beacon_seq`, as ingest
does for a coordinator — and each MN's IMU an AttitudeSample on
cofuse/{site}/attitude/{formation}/{node}, at the times of services/bench/schedule.py. Every
message's `t_ns` is its scheduled reading time on this machine's wall clock; it is published as
soon as that time has come, and how late it went out (the lag behind schedule) is measured.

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
from cofuse.shared.config import ConfigError, SiteConfig, load_site_config
from cofuse.shared.messages import AttitudeSample, RssBatch, encode
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording import RecordingError, load_model
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings, zenoh_settings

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


class LoadConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    zenoh: ZenohSettings
    site: SiteConfig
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

    def __init__(self, site: SiteConfig, start_ns: int) -> None:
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

    def __init__(self, site: SiteConfig, walk: Walk, model: LogDistance, seed: int) -> None:
        self.walk = walk
        self.model = model
        self.rn_positions = np.array([rn.position for rn in site.reference_nodes])
        self.body_offsets = np.array([f.body_offsets for f in site.formations], dtype=np.float64)
        self.rng = np.random.default_rng(seed)

    def _measure(self, d: np.ndarray) -> np.ndarray:
        rss = self.model.mean_rss(d) + self.rng.normal(0.0, self.model.sigma, d.shape)
        return np.clip(np.round(rss), -119.0, -1.0)

    def round(self, t_ns: np.ndarray) -> tuple[list, list]:
        """For every formation k at its round time t_ns[k]: (K, M, N) RN readings and (K, M, M)
        node-to-node readings (the diagonal unused), as nested lists."""
        host, yaw = self.walk.at(np.arange(len(t_ns)), t_ns)
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (K, 2, 2), level
        offsets = np.einsum("kab,kmb->kma", rotation, self.body_offsets)
        nodes = geometry.node_positions(host, offsets)  # (K, M, 2)
        to_rn = np.linalg.norm(nodes[:, :, None, :] - self.rn_positions[None, None], axis=-1)
        to_node = np.linalg.norm(nodes[:, :, None, :] - nodes[:, None, :, :], axis=-1)
        return self._measure(to_rn).tolist(), self._measure(to_node).tolist()


def build_config(args: argparse.Namespace) -> LoadConfig:
    site = load_site_config(args.site_config)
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
    site = config.site
    schedule = config.schedule
    K, M = schedule.formations, schedule.nodes_per_formation
    walk = Walk(site, config.start_ns)
    readings = Readings(site, walk, config.model, config.seed)
    rn_names = [rn.name for rn in site.reference_nodes]
    gateway = site.gateways[0].name
    names = [f.name for f in site.formations]
    nodes = [list(f.nodes) for f in site.formations]
    peers = [[[n for n in f.nodes if n != node] for node in f.nodes] for f in site.formations]
    counters = Counters(["published_rss", "published_attitude"])
    # Attitude events in time order within one IMU period: node (k, m) at its phase.
    attitude_order = np.argsort(schedule.attitude_phase_ns.ravel(), kind="stable").tolist()
    attitude_phase = schedule.attitude_phase_ns.ravel().tolist()
    rss_phase = schedule.rss_phase_ns.tolist()
    P, Q = schedule.period_ns, schedule.imu_period_ns
    end_ns = config.start_ns + round((config.warmup_s + config.duration_s + config.tail_s) * 1e9)
    window_begin, window_end = measured_window(config.start_ns, config.warmup_s, config.duration_s)
    lags = array.array("q")  # ns, one per message of the window: 8 bytes each
    finished = False
    with ServiceRuntime(config.zenoh, site.site, SERVICE, "main", counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        rss_pub = [session.declare_publisher(keys.rss(site.site, name, gateway)) for name in names]
        attitude_pub = [[session.declare_publisher(keys.attitude(site.site, name, node))
                         for node in formation_nodes]
                        for name, formation_nodes in zip(names, nodes)]
        log.info("publishing %d formations at %g Hz, attitude at %g Hz, from %d", K,
                 config.rate_hz, config.imu_rate_hz, config.start_ns)
        n_rss = n_attitude = 0
        z: list = []
        z_peer: list = []
        yaw: list = []
        while not runtime.stopping:
            r, k = divmod(n_rss, K)
            t_rss = config.start_ns + r * P + rss_phase[k]
            s, i = divmod(n_attitude, K * M)
            j = attitude_order[i]
            t_attitude = config.start_ns + s * Q + attitude_phase[j]
            t = min(t_rss, t_attitude)
            if t >= end_ns:
                finished = True
                break
            now = time.time_ns()
            if t > now:
                runtime.tick()
                runtime.wait((t - now) / 1e9)
                continue
            if t_rss <= t_attitude:
                if k == 0:
                    z, z_peer = readings.round(schedule.round_time_ns(np.arange(K), r))
                for m in range(M):
                    peer_rss = [z_peer[k][m][q] for q in range(M) if q != m]
                    batch = RssBatch(t_ns=t, gateway=gateway, formation=names[k],
                                     node=nodes[k][m], beacon_seq=r % SEQ_MODULUS, rn=rn_names,
                                     rss_dbm=z[k][m], peer=peers[k][m], peer_rss_dbm=peer_rss)
                    rss_pub[k].put(encode(batch))
                n_rss += 1
                counters.add("published_rss", M)
            else:
                if i == 0:
                    times = schedule.attitude_time_ns(s)
                    yaw = walk.at(np.repeat(np.arange(K), M), times.ravel())[1].tolist()
                fk, m = divmod(j, M)
                sample = AttitudeSample(t_ns=t, formation=names[fk], node=nodes[fk][m],
                                        roll=0.0, pitch=0.0, yaw=yaw[j])
                attitude_pub[fk][m].put(encode(sample))
                n_attitude += 1
                counters.add("published_attitude")
            if window_begin <= t < window_end:
                lags.append(time.time_ns() - t)
            if (n_rss + n_attitude) % TICK_EVERY == 0:
                runtime.tick()
    lag_ms = np.asarray(lags, dtype=np.float64) / 1e6 if lags else np.zeros(1)
    p99 = float(np.percentile(lag_ms, 99))
    report = LoadReport(published_rss=counters["published_rss"],
                        published_attitude=counters["published_attitude"],
                        lag_p50_ms=float(np.percentile(lag_ms, 50)), lag_p99_ms=p99,
                        lag_max_ms=float(lag_ms.max()), kept_up=p99 <= KEPT_UP_LAG_S * 1e3,
                        finished=finished)
    with open(config.report, "wb") as out:
        out.write(msgspec.json.encode(report))
    log.info("published %d RSS batches and %d attitude samples; lag p99 %.2f ms",
             report.published_rss, report.published_attitude, report.lag_p99_ms)
    return 0
