"""The pipeline benchmark's consumer: an independent subscriber to every estimate of a site that
notes, for each, when it arrived (wall clock, taken on Zenoh's callback thread as the sample is
handed over) beside the estimate's formation and `t_ns` (its round's reading time). The
analysis (services/bench/stats.py) turns these into latencies; the consumer itself computes
nothing, so it stays cheap at ten thousand estimates a second.

It decodes only `formation`, `t_ns` and the reading counts of each Estimate (a consumer reads
what it needs; the rest of the map is skipped), keeps every Health a fuser publishes (its counters
and gauges, in arrival order: the analysis follows its queue over the run), and on SIGTERM writes
everything it noted to --out (msgpack).
"""

from __future__ import annotations

import argparse
import logging
import time

import msgspec

from cofuse.shared import keys
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import Health, MessageError, decode
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings, zenoh_settings
from cofuse.shared.site import load_site

log = logging.getLogger("cofuse.bench.consumer")

SERVICE = "bench-consumer"
INBOX_CAPACITY = 200_000  # 20 s of 10 000 estimates a second, should the loop stall
POLL_S = 0.05
TAKE_MAX = 5000
HEALTH = None  # the inbox tag of a fuser's Health; an estimate's is its arrival time


class ConsumerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    zenoh: ZenohSettings
    site: str
    out: str
    health_period: float = 2.0


class EstimateStamp(msgspec.Struct):
    """The fields of an Estimate (docs/wire.md) that the benchmark needs."""

    formation: str
    t_ns: int
    readings_used: int
    readings_rejected: int


class HealthNote(msgspec.Struct, frozen=True):
    """One Health of a fuser as it arrived: `process` is "fuse/{instance}", the benchmark's
    name for the fuser's process."""

    process: str
    t_ns: int
    counters: dict[str, int]
    gauges: dict[str, float]

    @classmethod
    def of(cls, health: Health) -> HealthNote:
        return cls(f"{health.service}/{health.instance}", health.t_ns, health.counters,
                   health.gauges)


class Arrivals(msgspec.Struct):
    """What the consumer writes: column k is one estimate."""

    formation: list[str]
    t_ns: list[int]
    received_ns: list[int]
    readings: list[int]
    """The readings of the estimate's update (used + rejected by the robust gate): fewer than
    its round had means a part of the round was lost."""
    malformed: int
    dropped: int
    """Estimates the consumer's own inbox dropped (counted as lost by the analysis, and
    reported apart so a consumer too slow for the load is not mistaken for a slow pipeline)."""
    fuser_health: list[HealthNote] = []
    """Every fuser Health received, in arrival order: where rounds were lost, and the queue
    and latency each fuser showed before it dropped anything."""


_STAMP = msgspec.msgpack.Decoder(EstimateStamp)


def build_config(args: argparse.Namespace) -> ConsumerConfig:
    return ConsumerConfig(zenoh=zenoh_settings(args), site=load_site(args.site_config).site,
                          out=str(args.out), health_period=args.health_period)


def main(config: ConsumerConfig) -> int:
    counters = Counters(["estimates", "malformed"])
    arrivals = Arrivals([], [], [], [], 0, 0)
    with ServiceRuntime(config.zenoh, config.site, SERVICE, "main", counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        inbox = runtime.watch(Inbox(counters, INBOX_CAPACITY))

        def arrived(sample) -> None:
            inbox.offer_payload(time.time_ns(), sample)

        runtime.session.declare_subscriber(keys.estimate(config.site), arrived)
        runtime.session.declare_subscriber(keys.health(config.site, "fuse"),
                                           lambda sample: inbox.offer_payload(HEALTH, sample))
        while not runtime.stopping:
            # What came in the last POLL_S, taken at once: waiting in `take` instead woke this
            # loop for each estimate (thousands a second), a thread switch and a GIL hand-over
            # each. The arrival times are the callbacks', whenever the loop takes them.
            runtime.wait(POLL_S)
            _note(inbox.take(TAKE_MAX), arrivals, counters)
            runtime.tick()
        _note(inbox.take(len(inbox)), arrivals, counters)
    arrivals.malformed = counters["malformed"]
    arrivals.dropped = counters["inbox_full"] + counters["oversized_input"]
    with open(config.out, "wb") as out:
        out.write(msgspec.msgpack.encode(arrivals))
    log.info("noted %d estimates in %s", len(arrivals.t_ns), config.out)
    return 0


def _note(items: list[tuple[int | None, bytes]], arrivals: Arrivals, counters: Counters) -> None:
    for received_ns, payload in items:
        try:
            if received_ns is HEALTH:
                arrivals.fuser_health.append(HealthNote.of(decode(Health, payload)))
                continue
            stamp = _STAMP.decode(payload)
        except (msgspec.DecodeError, MessageError) as exc:
            counters.drop("malformed", str(exc))
            continue
        arrivals.formation.append(stamp.formation)
        arrivals.t_ns.append(stamp.t_ns)
        arrivals.received_ns.append(received_ns)
        arrivals.readings.append(stamp.readings_used + stamp.readings_rejected)
        counters.add("estimates")
