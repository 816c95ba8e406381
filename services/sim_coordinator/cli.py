"""Simulated Z-Stack coordinator: a scenario's formations, as real MT frames on a serial line.

Every beacon period (default 0.1 s, i.e. 10 Hz) it writes, for each mobile node of each simulated
formation, one AF_INCOMING_MSG with ClusterId 0xFC01 carrying the RSS of that node's beacon at
every RN that heard it, plus what it heard from its buddies; every --calibration-period one RN
(in turn) reports the RSS it heard from the other RNs (ClusterId 0xFC02). It publishes where each
formation really is as GroundTruth on cofuse/{site}/truth/{formation}, stamped with the beacon
time.

The radio comes from the estimation core's simulator (shared/simulate.py) with the site file's
RN positions and body offsets; each formation walks the scenario's path back and forth, formation
k of K a k/K cycle ahead (see shared/live_sim.py). Two simulators given the same --epoch,
--period and --formations agree on where every formation is, so `cofuse sim-imu` needs no link
to this process.

--port takes `pty:LINK` (create a pseudo-terminal and a symlink LINK to it, for `cofuse ingest
--port LINK`), `socket://HOST:PORT` (serve there, for `cofuse ingest --port socket://HOST:PORT`)
or a pyserial URL to write to.

example:
  cofuse sim-coordinator --scenario paper-2d --port pty:/tmp/cofuse/gw0 --site-config configs/site.toml
"""

from __future__ import annotations

import argparse
import logging
import math

import msgspec
import numpy as np
from cofuse.shared import keys, mt
from cofuse.shared.config import ConfigError
from cofuse.shared.live_sim import (
    DEFAULT_PERIOD_S,
    NS,
    TRUTH_MODELS,
    BeaconSimulator,
    FormationWalk,
    site_scenario,
)
from cofuse.shared.messages import GroundTruth, encode
from cofuse.shared.pathloss import PathLossModel
from cofuse.shared.scenarios import BUILTIN_SCENARIOS, ScenarioError, load_scenario
from cofuse.shared.serial_io import (
    SimulatedPort,
    check_simulated_port,
    open_simulated_port,
)
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    now_ns,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site, require_addresses

log = logging.getLogger("cofuse.sim-coordinator")

SERVICE = "sim-coordinator"
ENDPOINT = 0x0A  # the application endpoint cofuse's firmware uses on every node
AF_LAYOUTS = ("short", "long")
# Link quality the simulated stack reports: ZigBee LQI rises with RSS; this linear map from
# -100..-20 dBm onto 0..255 is what TI's CC2652 roughly does.
_LQI_SLOPE = 255 / 80


class SimCoordinatorConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    scenario: str
    port: str
    gateway: str
    formations: int
    period: float
    epoch: float
    seed: int
    truth: str
    loss: float
    nlos: float
    sensitivity: float
    calibration_period: float
    af_layout: str
    duration: float | None
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True,
                        help=f"scenario whose path the formations walk: {', '.join(BUILTIN_SCENARIOS)}, "
                             "a name from configs/scenarios/ or a TOML file")
    parser.add_argument("--port", required=True, metavar="SPEC",
                        help="where to write the frames: pty:LINK, socket://HOST:PORT (served), "
                             "or a pyserial URL")
    parser.add_argument("--gateway", default=None, metavar="NAME",
                        help="the gateway this simulates (instance name; default: the site "
                             "file's first gateway)")
    parser.add_argument("--formations", type=int, default=None, metavar="K",
                        help="simulate the site file's first K formations (default: all)")
    parser.add_argument("--period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                        help="beacon period (default: %(default)s s = 10 Hz)")
    parser.add_argument("--epoch", type=float, default=0.0, metavar="UNIX_SECONDS",
                        help="wall-clock time at which formation 1 is at the start of the path; "
                             "give every simulator of one run the same value (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--truth", choices=sorted(TRUTH_MODELS), default="log",
                        help="path-loss model the RSS is drawn from: the paper's log fit or "
                             "IEEE 802.15.4 (default: %(default)s)")
    parser.add_argument("--loss", type=float, default=0.02,
                        help="probability that an RN misses a beacon (default: %(default)s)")
    parser.add_argument("--nlos", type=float, default=0.0,
                        help="share of readings attenuated by N(8, 5²) dB as if obstructed "
                             "(default: %(default)s)")
    parser.add_argument("--sensitivity", type=float, default=-100.0, metavar="DBM",
                        help="weakest RSS a radio reports (default: %(default)s)")
    parser.add_argument("--calibration-period", type=float, default=1.0, metavar="SECONDS",
                        help="how often one RN reports RN-to-RN readings; 0 disables "
                             "(default: %(default)s)")
    parser.add_argument("--af-layout", choices=AF_LAYOUTS, default="long",
                        help="AF_INCOMING_MSG layout: short = 17 + Len bytes (Z-Stack 1.2), "
                             "long = 20 + Len with MacSrcAddr and Radius (Z-Stack 3) "
                             "(default: %(default)s)")
    parser.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                        help="stop after this long (default: run until stopped)")
    add_service_arguments(parser)


def build_config(args: argparse.Namespace) -> SimCoordinatorConfig:
    site = load_site(args.site_config)
    if args.gateway is None:
        if not site.gateways:
            raise ConfigError(f"{args.site_config}: `$.gateways` is empty and no --gateway given")
        gateway = site.gateways[0].name
    elif args.gateway in {g.name for g in site.gateways}:
        gateway = args.gateway
    else:
        raise ConfigError(f"{args.site_config}: gateway {args.gateway!r} (--gateway) is not in "
                          "`$.gateways`")
    count = len(site.formations) if args.formations is None else args.formations
    if not 1 <= count <= len(site.formations):
        raise ConfigError(f"{args.site_config}: --formations {count} but `$.formations` has "
                          f"{len(site.formations)}")
    # The frames it writes carry the addresses of every RN and of the simulated formations' nodes.
    simulated = [node for formation in site.formations[:count] for node in formation.nodes]
    require_addresses(site, args.site_config, [*site.rn_names, *simulated],
                      "cofuse sim-coordinator")
    if not (math.isfinite(args.period) and args.period > 0):
        raise ConfigError(f"--period must be positive, not {args.period}")
    if not args.calibration_period >= 0:
        raise ConfigError(f"--calibration-period must be >= 0, not {args.calibration_period}")
    if not (0.0 <= args.loss < 1.0 and 0.0 <= args.nlos <= 1.0):
        raise ConfigError("--loss must lie in [0, 1) and --nlos in [0, 1]")
    return SimCoordinatorConfig(
        zenoh=zenoh_settings(args), site=site, scenario=args.scenario,
        port=check_simulated_port(args.port),
        gateway=gateway, formations=count, period=args.period, epoch=args.epoch, seed=args.seed,
        truth=args.truth, loss=args.loss, nlos=args.nlos, sensitivity=args.sensitivity,
        calibration_period=args.calibration_period, af_layout=args.af_layout,
        duration=args.duration, health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build, lambda built: main(*built))


def build(args: argparse.Namespace) -> tuple[SimCoordinatorConfig, list[BeaconSimulator]]:
    config = build_config(args)
    return config, build_simulators(config)


def build_simulators(config: SimCoordinatorConfig) -> list[BeaconSimulator]:
    """One BeaconSimulator per simulated formation; ConfigError if the site does not fit."""
    try:
        scenario = load_scenario(config.scenario)
        simulators = []
        for index, formation in enumerate(config.site.formations[:config.formations]):
            walk = FormationWalk(site_scenario(scenario, config.site, formation),
                                 period_ns=round(config.period * NS), index=index,
                                 count=config.formations, epoch_ns=round(config.epoch * NS))
            heights = config.site.height_delta(formation.name)
            simulators.append(BeaconSimulator(walk, truth=TRUTH_MODELS[config.truth],
                                              seed=config.seed, index=index, loss=config.loss,
                                              nlos_fraction=config.nlos, height_delta=heights))
    except ScenarioError as error:
        raise ConfigError(f"scenario {config.scenario!r} with this site file: {error}") from None
    return simulators


class FrameWriter:
    """Turns the simulated readings into the bytes a coordinator writes."""

    def __init__(self, config: SimCoordinatorConfig, truth: PathLossModel) -> None:
        self.site = config.site
        self.long_layout = config.af_layout == "long"
        self.sensitivity = config.sensitivity
        self.truth = truth
        self.rng = np.random.default_rng([config.seed, 0x5EED])

    def _readings(self, addresses: list[int], rss: np.ndarray) -> list[tuple[int, int]]:
        """(address, int8 dBm) of the readings that a radio would report."""
        return [(address, max(-128, min(127, round(value))))
                for address, value in zip(addresses, rss)
                if math.isfinite(value) and value >= self.sensitivity]

    def frame(self, cluster: int, src: int, seq: int, readings: list[tuple[int, int]],
              t_ns: int) -> bytes:
        strongest = max((r for _, r in readings), default=-100)
        lqi = int(max(0, min(255, (strongest + 100) * _LQI_SLOPE)))
        return mt.af_incoming_frame(mt.AfIncomingMsg(
            group_id=0, cluster_id=cluster, src_addr=src, src_endpoint=ENDPOINT,
            dst_endpoint=ENDPOINT, was_broadcast=0, link_quality=lqi, security_use=0,
            timestamp=(t_ns // 1_000_000) & 0xFFFFFFFF, trans_seq=seq & 0xFF,
            data=mt.encode_rss_payload(seq & 0xFFFF, readings),
            mac_src_addr=src if self.long_layout else None,
            radius=30 if self.long_layout else None))

    def formation_frames(self, formation_index: int, beacon_rss: np.ndarray, seq: int,
                         t_ns: int) -> list[bytes]:
        """One 0xFC01 frame per node: its beacon at every RN, and its buddies' beacons."""
        formation = self.site.formations[formation_index]
        rn_addresses = [rn.address for rn in self.site.reference_nodes]
        mn_by_name = {mn.name: mn for mn in self.site.mobile_nodes}
        frames = []
        for i, node in enumerate(formation.nodes):
            readings = self._readings(rn_addresses, beacon_rss[i])
            buddies = [k for k in range(len(formation.nodes)) if k != i]
            if buddies:
                distance = np.array([self.site.peer_distance(formation.name, i, k)
                                     for k in buddies])
                peer_rss = (self.truth.mean_rss(distance)
                            + self.rng.normal(0.0, self.truth.sigma, len(buddies)))
                readings += self._readings([mn_by_name[formation.nodes[k]].address
                                            for k in buddies], peer_rss)
            frames.append(self.frame(mt.CLUSTER_MN_RSS, mn_by_name[node].address, seq,
                                     readings, t_ns))
        return frames

    def calibration_frame(self, rn_index: int, seq: int, t_ns: int) -> bytes:
        """RN `rn_index` reporting what it heard from every other RN."""
        rns = self.site.reference_nodes
        others = [j for j in range(len(rns)) if j != rn_index]
        distance = np.array([self.site.rn_distance(j, rn_index) for j in others])
        rss = self.truth.mean_rss(distance) + self.rng.normal(0.0, self.truth.sigma, len(others))
        readings = self._readings([rns[j].address for j in others], rss)
        return self.frame(mt.CLUSTER_RN_RSS, rns[rn_index].address, seq, readings, t_ns)


def main(config: SimCoordinatorConfig, simulators: list[BeaconSimulator]) -> int:
    site = config.site
    counters = Counters(["beacons", "frames_written", "truth_published"])
    writer = FrameWriter(config, TRUTH_MODELS[config.truth])
    period_ns = round(config.period * NS)
    epoch_ns = round(config.epoch * NS)
    calibration_every = (max(1, round(config.calibration_period / config.period))
                         if config.calibration_period > 0 else 0)
    try:
        port: SimulatedPort = open_simulated_port(config.port)
    except (OSError, ValueError) as error:
        log.error("cannot open %s: %s", config.port, error)
        return 1
    log.info("writing MT frames to %s", port.description)
    try:
        with ServiceRuntime(config.zenoh, site.site, SERVICE, config.gateway, counters,
                            health_period=config.health_period) as runtime:
            if runtime.session is None:
                return 0
            truth_publishers = [runtime.session.declare_publisher(keys.truth(site.site, f.name))
                                for f in site.formations[:config.formations]]
            started = now_ns()
            stop_at = None if config.duration is None else started + round(config.duration * NS)
            beacon = -(-(started - epoch_ns) // period_ns)  # the first beacon time from now on
            while not runtime.stopping:
                t_ns = epoch_ns + beacon * period_ns
                if stop_at is not None and t_ns > stop_at:
                    break
                if runtime.wait(max(0.0, (t_ns - now_ns()) / NS)):
                    break
                late = (now_ns() - t_ns) // period_ns
                if late > 0:
                    counters.drop("late_beacons", "the simulator fell behind real time", n=late)
                    beacon += late
                    continue
                for index, simulator in enumerate(simulators):
                    truth = simulator.at(t_ns)
                    formation = site.formations[index]
                    for frame in writer.formation_frames(index, truth.rss, beacon, t_ns):
                        _write(port, frame, counters)
                    truth_publishers[index].put(encode(GroundTruth(
                        t_ns=t_ns, formation=formation.name, position=truth.position.tolist(),
                        velocity=truth.velocity.tolist(), node=list(formation.nodes),
                        node_position=truth.node_positions.tolist(),
                        roll=float(truth.attitude[0]), pitch=float(truth.attitude[1]),
                        yaw=float(truth.attitude[2]))))
                    counters.add("truth_published")
                if calibration_every and beacon % calibration_every == 0:
                    rn_index = (beacon // calibration_every) % len(site.reference_nodes)
                    _write(port, writer.calibration_frame(rn_index, beacon, t_ns), counters)
                counters.add("beacons")
                beacon += 1
                runtime.tick()
    finally:
        port.close()
    return 0


def _write(port: SimulatedPort, frame: bytes, counters: Counters) -> None:
    if port.write(frame):
        counters.add("frames_written")
    else:
        counters.drop("frames_unread", "nobody is reading the port and its buffer is full")
