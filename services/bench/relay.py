"""The pipeline benchmark's relay: a fuser that fuses nothing, for `--transport-only`.

It receives exactly as `cofuse fuse` does — channel subscriptions to its own formations (the
site's pair when it owns them all) drained into the same inbox (services/fuse/intake.py) — reads
the few fields of each message it needs, and publishes, for every coordinator round whose
nodes' batches are all in, an Estimate of the size a fuser's has (a 2-node formation's position,
velocity, 4×4 covariance and node positions) with the round's reading time and readings on the
formation's estimate key, when a fuser would release the round: once every node of the
formation has an attitude sample at or after its time. So a run measures what the machine
spends carrying the pipeline's messages (the generator's puts, the router, the fusers' receiving
and publishing, the consumer) with fusing that costs nothing — the floor under any fuser at
that load (docs/scaling.md) — and its latencies split as a fuser's do.

Its instances split the formations by the same rendezvous hashing as the fusers, over the fixed
list --instances (no liveliness: nothing joins or leaves in a benchmark run). Its Health is
published as `fuse/{instance}` with the fuser's counters (`batches`, `attitude_samples`,
`estimates`) and inbox gauges, so that the benchmark reads it as it reads a fuser's.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import deque

import msgspec
from cofuse.services.fuse.cli import DRAIN_MAX, PASS_S
from cofuse.services.fuse.intake import RSS, Intake
from cofuse.services.fuse.shards import ShardMap
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import Estimate, encode
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings, zenoh_settings
from cofuse.shared.site import Formation, Site, load_site

log = logging.getLogger("cofuse.bench.relay")

SERVICE = "fuse"  # read by the benchmark as a fuser's Health (module docstring)


class RelayConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    zenoh: ZenohSettings
    site: Site
    instance: str
    instances: tuple[str, ...]
    health_period: float = 2.0


class _Round(msgspec.Struct):
    """What the relay reads of an RssBatch (docs/wire.md)."""

    t_ns: int
    formation: str
    beacon_seq: int | None = None
    rss_dbm: list[float] = []


class _Sample(msgspec.Struct):
    """What the relay reads of an AttitudeSample."""

    t_ns: int
    formation: str
    node: str


_ROUND = msgspec.msgpack.Decoder(_Round)
_SAMPLE = msgspec.msgpack.Decoder(_Sample)


class Relay:
    """Rounds in, an Estimate-sized message per complete round out, when a fuser would release
    it: once every node of the formation has an attitude sample at or after the round's time.

    A formation's batches come on one key (its gateway's), in order, so a batch of another round
    closes the open one: a round with a batch lost on the way is never published, and the
    benchmark counts it lost."""

    def __init__(self, formations: list[Formation], instance: str, dim: int) -> None:
        self.estimates = {f.name: _template(f, instance, dim) for f in formations}
        self.nodes = {f.name: len(f.nodes) for f in formations}
        self.open: dict[str, list] = {}
        """Each formation's open round: [beacon_seq, t_ns, batches, readings]."""
        self.held: dict[str, deque[tuple[int, int]]] = {f.name: deque() for f in formations}
        """Each formation's complete rounds waiting for attitude: (t_ns, readings)."""
        self.newest: dict[str, dict[str, int]] = {f.name: {} for f in formations}
        """Each formation's newest attitude time per node."""
        self.malformed = 0

    def _read(self, decoder: msgspec.msgpack.Decoder, payload: bytes):
        """The payload's fields, or None (counted) when it is not that message."""
        try:
            return decoder.decode(payload)
        except msgspec.DecodeError:
            self.malformed += 1
            return None

    def rss(self, payload: bytes) -> list[tuple[str, bytes]]:
        batch = self._read(_ROUND, payload)
        if batch is None or batch.formation not in self.estimates:
            return []
        name = batch.formation
        seen = self.open.get(name)
        if seen is None or seen[0] != batch.beacon_seq:
            seen = self.open[name] = [batch.beacon_seq, batch.t_ns, 0, 0]
        seen[2] += 1
        seen[3] += len(batch.rss_dbm)
        if seen[2] < self.nodes[name]:
            return []
        del self.open[name]
        self.held[name].append((seen[1], seen[3]))
        return self._release(name)

    def attitude(self, payload: bytes) -> list[tuple[str, bytes]]:
        sample = self._read(_SAMPLE, payload)
        newest = None if sample is None else self.newest.get(sample.formation)
        if newest is None:
            return []
        if sample.t_ns > newest.get(sample.node, -1):
            newest[sample.node] = sample.t_ns
        return self._release(sample.formation)

    def _release(self, name: str) -> list[tuple[str, bytes]]:
        held, newest = self.held[name], self.newest[name]
        if not held or len(newest) < self.nodes[name]:
            return []
        clock = min(newest.values())
        out = []
        estimate = self.estimates[name]
        while held and held[0][0] <= clock:
            estimate.t_ns, estimate.readings_used = held.popleft()
            out.append((name, encode(estimate)))
        return out


def build_config(args: argparse.Namespace) -> RelayConfig:
    instances = tuple(dict.fromkeys(name for name in args.instances.split(",") if name))
    if args.instance not in instances:
        raise ConfigError(f"--instances {args.instances!r} does not name this relay's "
                          f"--instance {args.instance!r}")
    return RelayConfig(zenoh=zenoh_settings(args), site=load_site(args.site_config),
                       instance=args.instance, instances=instances,
                       health_period=args.health_period)


def _template(formation: Formation, instance: str, dim: int) -> Estimate:
    nodes = list(formation.nodes)
    return Estimate(t_ns=0, formation=formation.name, position=[0.0] * dim,
                    velocity=[0.0] * dim, covariance=[0.0] * (2 * dim) ** 2,
                    covariance_dim=2 * dim, node=nodes,
                    node_position=[[0.0] * dim for _ in nodes], readings_used=0,
                    readings_rejected=0, attitude_age_ns=0, fuser=instance)


def main(config: RelayConfig) -> int:
    site = config.site
    counters = Counters(["batches", "attitude_samples", "estimates", "malformed"])
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        shards = ShardMap(config.instance, [f.name for f in site.formations])
        shards.update(config.instances)
        intake = Intake(runtime, site.site, (f.name for f in site.formations), counters)
        intake.own(shards.owned)
        owned = [f for f in site.formations if f.name in shards.owned]
        publishers = {f.name: runtime.session.declare_publisher(keys.estimate(site.site, f.name))
                      for f in owned}
        relay = Relay(owned, config.instance, site.dim)
        reported_malformed = 0
        log.info("relaying %d formations", len(owned))
        while not runtime.stopping:
            started = time.monotonic()
            intake.pull()
            items = intake.inbox.take(DRAIN_MAX)
            out = []
            batches = 0
            for kind, payload in items:
                if kind == RSS:
                    batches += 1
                    out += relay.rss(payload)
                else:
                    out += relay.attitude(payload)
            for name, payload in out:
                publishers[name].put(payload)
            counters.add("batches", batches)
            counters.add("attitude_samples", len(items) - batches)
            counters.add("estimates", len(out))
            if relay.malformed > reported_malformed:
                counters.drop("malformed", "a payload that is not an RssBatch or an "
                              "AttitudeSample", n=relay.malformed - reported_malformed)
                reported_malformed = relay.malformed
            runtime.tick()
            idle = PASS_S - (time.monotonic() - started)
            if idle > 0:
                runtime.wait(idle)
    return 0
