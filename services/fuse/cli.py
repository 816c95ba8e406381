"""Cooperative EKF of a site's formations: RSS batches and attitude in, fused positions out.

Subscribes to the site's RSS batches (cofuse/{site}/rss/*/*) and attitude
(cofuse/{site}/attitude/*/*) — a fuser sharing the site with others to its own formations'
(cofuse/{site}/rss/{formation}/*, ...), services/fuse/intake.py — and the calibration model
(cofuse/{site}/calibration/model, queried at start so that a fuser started long after `cofuse
calibrate` has the current model at once). It groups each formation's readings into epochs —
coordinator rounds by `beacon_seq`, or fixed windows of message time for receivers that report on
their own clocks (--grouping, shared/tracking/rounds.py) — holds each epoch until every IMU of the
formation has reported a sample at or after the round's time, takes each node's attitude nearest
in time among the two samples bracketing it (within --max-attitude-age, else the estimate is
flagged `attitude_stale`), advances the track by the time between rounds' timestamps, fuses the
round with the batched EKF and publishes one Estimate on cofuse/{site}/estimate/{formation} per
round. A round waits for its attitude until the newest attitude sample of any node is
--max-attitude-age past it (that node's IMU went quiet), or for as long in wall time when no IMU
reports at all. A model applies to the rounds from its `valid_from_ns` on (the calibration service
schedules each refit a second ahead), so the estimates depend on message times only, and `cofuse
track` on a recording of the same traffic reproduces them (docs/record-replay.md).

A track starts from a multilateration fix on three or more anchors and re-initialises when its
innovations stay inconsistent (the estimate's `track_start` says so). Readings of a round already
fused and rounds older than the formation's last update are dropped and counted; so are malformed payloads, which never reach the filter. Until a model is known (from
`cofuse calibrate`, or --model FILE) the newest 10 000 batches and attitude samples are kept
(`waiting_for_model`; older ones are dropped, batches counted as `no_model_yet`); the rounds
before the first model's `valid_from_ns` are dropped as `rounds_before_model`. On SIGTERM or
Ctrl-C it fuses what it has received and the rounds still open or waiting, publishes their
estimates, and exits.

Tracking settings come from --settings FILE (TOML, as `cofuse tune` writes it and `cofuse track
--settings` reads it: shared/tracking/settings.py; unknown keys are an error), each overridden by
its flag.
Health counters go to cofuse/{site}/health/fuse/{instance}.

examples:
  cofuse fuse --site-config configs/site.toml
  cofuse fuse --formation cart1 --formation cart2 --instance east --robust gate
  cofuse fuse --model calibration.json        # pin a model fitted by `cofuse calibrate-offline`
"""

from __future__ import annotations

import argparse
import logging
import queue
import time
from collections import deque
from pathlib import Path

import msgspec
import zenoh
from cofuse.services.fuse.current_model import CurrentModel
from cofuse.services.fuse.intake import INBOX_CAPACITY, MAX_PAYLOAD_BYTES, RSS, Intake
from cofuse.services.fuse.shards import ShardMap
from cofuse.shared import keys
from cofuse.shared.clock import add_clock_check_argument
from cofuse.shared.config import ConfigError
from cofuse.shared.full_collections import FullCollections
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import PathLossModelMsg, encode
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    StopRequested,
    ZenohSettings,
    add_service_arguments,
    run_service,
    stop_raises,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site
from cofuse.shared.tracking.settings import (
    TrackingSettings,
    add_tracking_arguments,
    tracking_settings,
)

log = logging.getLogger("cofuse.fuse")

SERVICE = "fuse"
MODEL_INBOX_CAPACITY = 100
"""Models and replies to the model query waiting for the next pass: a handful at most (the
calibration service publishes one every few minutes); a flood on the model's key is dropped."""
POLL_S = 0.02  # the longest the loop sleeps: bounds the idle-flush and shutdown latency
DRAIN_MAX = 5000
PASS_S = 0.010
"""The shortest a pass of the main loop takes: one that found little to do sleeps the rest. So the
formations whose rounds came in those 10 ms are fused in one stacked update, which costs about
as much as one formation's alone (`cofuse bench engine`: some 200 µs at K = 1, a few µs per
formation at K = 100), and empty channels are polled 100 times a second. 10 ms is a fifth of the
processing latency allowed (50 ms p99); a loaded fuser's passes take longer and never sleep."""
BACKLOG = INBOX_CAPACITY  # messages kept while no model is known (see phase 1)
MODEL_QUERY_TIMEOUT_S = 2.0
MODEL_RETRY_S = 1.0  # while no model is known, ask again this often (a calibration service
# started later publishes on its own, but a put racing the fuser's subscription can be missed)
SHARD_QUERY_TIMEOUT_S = 1.0  # the ready fusers' tokens, asked once at start
RESUME_QUERY_TIMEOUT_S = 1.0  # the last estimates, from the router's cache

COUNTERS = ("batches", "attitude_samples", "models", "epochs", "estimates", "attitude_stale",
            "dropped_late", "late_readings", "future_timestamp", "diverged", "malformed",
            "no_model_yet", "rounds_before_model", "models_late", "formations_owned", "resumed",
            "handed_over", "latency_p50_ms", "latency_p99_ms", "estimates_per_s", "ahead_of_clock", "behind_clock", "oversized",
            "missing_rounds")

# Model inbox item kinds.
MODEL, MODEL_REPLY = "model", "model_reply"


class FuseConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    formations: tuple[str, ...]
    """Formations this fuser runs (all of the site's when every one is listed)."""
    settings: TrackingSettings
    model: PathLossModelMsg | None
    """A pinned model (--model FILE); None follows the calibration service."""
    instance: str = "main"
    health_period: float = 2.0
    clock_check: bool = True
    """Drop readings and attitude stamped too far from this host's clock (shared/clock.py)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--formation", metavar="NAME", action="append", default=[],
                        help="run this formation of the site file (repeatable; default: all). "
                             "Split a large site over several fusers with distinct --instance")
    parser.add_argument("--model", metavar="FILE", type=Path, default=None,
                        help="use this path-loss model (JSON, as `cofuse calibrate-offline` "
                             "writes and `cofuse calibrate --state` keeps) and ignore the "
                             "calibration service's")
    add_tracking_arguments(parser, live=True)
    add_clock_check_argument(parser, "readings and attitude")
    add_service_arguments(parser, instance="fuser")


def build_config(args: argparse.Namespace) -> FuseConfig:
    site = load_site(args.site_config)
    known = [f.name for f in site.formations]
    unknown = [name for name in args.formation if name not in known]
    if unknown:
        raise ConfigError(f"{args.site_config}: --formation {unknown[0]!r} is not in "
                          f"`$.formations` (known: {', '.join(known) or 'none'})")
    formations = tuple(dict.fromkeys(args.formation)) or tuple(known)
    if not formations:
        raise ConfigError(f"{args.site_config}: `$.formations` is empty: nothing to fuse")
    settings = tracking_settings(args)
    model = None
    if args.model is not None:
        try:
            model = load_model(args.model)
        except RecordingError as exc:
            raise ConfigError(str(exc)) from None
    return FuseConfig(zenoh=zenoh_settings(args), site=site, formations=formations,
                      settings=settings, model=model, instance=args.instance,
                      health_period=args.health_period, clock_check=args.clock_check)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def _describe(model: PathLossModelMsg) -> str:
    return (f"{model.kind} A={model.A:.2f} dBm n={model.n:.3f} sigma={model.sigma:.2f} dB "
            f"from {model.n_samples} samples")


class LoadGauges:
    """What the fuser's Health shows of its load before anything is dropped, besides its inbox's
    depth and queue age (shared/inbox.py): over the last health period, the latency from an
    epoch's reading time to its estimate's publication (p50, p99) and the estimates per second."""

    def __init__(self, counters: Counters) -> None:
        self.counters = counters
        self._latencies_ms: list[float] = []
        self._since = time.monotonic()

    def published(self, estimate_t_ns: list[int]) -> None:
        """Estimates of these reading times were just published. One clock reading for the
        estimates of a pass, published one after the other (a few ms for hundreds): each one's
        latency is read as of the last put, never shorter than it was."""
        now = time.time_ns()
        self._latencies_ms.extend([(now - t_ns) * 1e-6 for t_ns in estimate_t_ns])

    def report(self) -> None:
        now = time.monotonic()
        if self._latencies_ms:
            ordered = sorted(self._latencies_ms)
            for name, q in (("latency_p50_ms", 0.50), ("latency_p99_ms", 0.99)):
                value = ordered[min(len(ordered) - 1, int(q * len(ordered)))]
                self.counters.set(name, max(0, round(value)))
        self.counters.set("estimates_per_s", round(len(self._latencies_ms)
                                                   / max(now - self._since, 1e-9)))
        self._latencies_ms.clear()
        self._since = now


def main(config: FuseConfig) -> int:
    site = config.site
    counters = Counters(COUNTERS)
    current = CurrentModel(counters, config.model)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        # The model's subscription (a message every few minutes) and the replies to its query
        # come as callbacks on Zenoh's threads, which only keep the payload's bytes (or the
        # Reply) in an inbox of their own.
        models: Inbox = Inbox(counters, MODEL_INBOX_CAPACITY, name="model_inbox",
                              max_payload_bytes=MAX_PAYLOAD_BYTES)

        # Ownership: the formations that rendezvous hashing over the ready fusers gives this
        # one (services/fuse/shards.py), followed as fusers come and go.
        members: queue.Queue = queue.Queue()
        shard_key = keys.shard(site.site, SERVICE)
        membership = session.liveliness().declare_subscriber(  # noqa: F841 - kept while fusing
            shard_key, lambda sample: members.put((sample.kind, str(sample.key_expr))))
        shards = ShardMap(config.instance, config.formations)
        live = {keys.parse(str(reply.ok.key_expr)).instance
                for reply in session.liveliness().get(shard_key, timeout=SHARD_QUERY_TIMEOUT_S)
                if reply.ok is not None}
        shards.update(live)
        # RSS and attitude: (kind, payload bytes) items that this loop drains from its channel
        # subscriptions in batches, bounded in items and in bytes; the subscriptions follow
        # what this fuser owns (services/fuse/intake.py).
        intake = Intake(runtime, site.site, (f.name for f in site.formations), counters)
        intake.own(shards.owned)
        inbox, pull = intake.inbox, intake.pull
        publishers: dict[str, object] = {}

        def publish_for(name: str) -> None:
            publishers[name] = session.declare_publisher(keys.estimate(site.site, name))

        for name in config.formations:
            if name in shards.owned:
                publish_for(name)
        model_key = keys.calibration_model(site.site)
        if current.model is None:
            session.declare_subscriber(model_key,
                                       lambda sample: models.offer_payload(MODEL, sample))

        def ask_for_model() -> None:
            session.get(model_key, lambda reply: models.offer((MODEL_REPLY, reply)),
                        timeout=MODEL_QUERY_TIMEOUT_S)

        def take_model(kind: str, item: object) -> PathLossModelMsg | None:
            if kind == MODEL_REPLY:
                item = item.ok  # a Reply: its sample, or None for an error reply
                if item is None:
                    counters.drop("model_query_errors", "the calibration service answered with "
                                                        "an error")
                    return None
                item = item.payload.to_bytes()
            model = current.offer(item)
            if model is not None:
                log.info("using the calibration service's model: %s", _describe(model))
                runtime.publish_health()  # let observers see the model arrive at once
            return model

        # Phase 1: join the network and take the current model. The filter's modules (scipy,
        # filterpy) take over a second to import on a 2-core gateway PC, so they are loaded only
        # once the model is known: a fuser started late still has the model within a second.
        # What arrives before the model is kept (the newest BACKLOG items) and fused once the
        # model is known: the model decides from its valid_from_ns which rounds it applies to,
        # whichever subscription's thread delivered first.
        backlog: deque[tuple[str, object]] = deque()
        next_query = 0.0
        while current.model is None and not runtime.stopping:
            if time.monotonic() >= next_query:
                ask_for_model()
                next_query = time.monotonic() + MODEL_RETRY_S
            for kind, item in models.take(MODEL_INBOX_CAPACITY, timeout=POLL_S):
                take_model(kind, item)
            if current.model is not None:
                break  # what the channels hold now is for the filter
            pull()
            items = inbox.take(len(inbox))
            if items and not backlog:
                log.warning("no path-loss model yet: start `cofuse calibrate` or give "
                            "--model FILE; the newest %d messages are kept for it", BACKLOG)
            backlog.extend(items)
            for _ in range(len(backlog) - BACKLOG):
                if backlog.popleft()[0] == RSS:
                    counters.add("batches")
                    counters.drop("no_model_yet", "no path-loss model came in time")
                else:
                    counters.add("attitude_samples")
            if items:
                counters.set("waiting_for_model", len(backlog))
            runtime.tick()
        if runtime.stopping:
            return 0
        if current.pinned:
            log.info("using the model given by --model: %s", _describe(current.model))

        try:
            with stop_raises():  # nothing is fused yet: a stop need not wait for the import
                from cofuse.services.fuse.fusion import (
                    Fuser,  # the numerical stack, see phase 1
                )
        except StopRequested:
            log.info("stopped while loading the filter: the %d messages kept for it are not "
                     "fused", len(backlog))
            return 0

        fuser = Fuser(site, [site.formation_by_name[n] for n in config.formations
                             if n in shards.owned],
                      config.settings, current.model, counters, from_start=current.pinned,
                      instance=config.instance,
                      clock=time.time_ns if config.clock_check else None)
        gauges = LoadGauges(counters)
        # The modules, the site and the formations' state live as long as the process: out of
        # the collector's sight; its full collections come from this loop (shared/full_collections.py).
        collections = FullCollections()

        def resume(names: set[str]) -> None:
            """Continue each formation in `names` from its last published estimate (the
            router keeps them: services/router/cache.py)."""
            if not names:
                return
            for reply in session.get(keys.estimate(site.site), timeout=RESUME_QUERY_TIMEOUT_S):
                if reply.ok is None:
                    continue
                if len(reply.ok.payload) > MAX_PAYLOAD_BYTES:  # a storage that keeps any size
                    counters.drop("oversized", "a stored estimate over "
                                               f"{MAX_PAYLOAD_BYTES} bytes")
                elif keys.parse(str(reply.ok.key_expr)).formation in names:
                    fuser.resume(reply.ok.payload.to_bytes())

        def publish(estimates) -> None:
            published: list[int] = []  # their reading times
            for estimate in estimates:
                publisher = publishers.get(estimate.formation)
                if publisher is not None:
                    publisher.put(encode(estimate))
                    published.append(estimate.t_ns)
            if published:
                gauges.published(published)
                counters.add("estimates", len(published))

        def take_models() -> None:
            """The models that came since the last pass, before the readings drained with
            them: a model applies from its `valid_from_ns` (which the calibration service
            sets a second ahead), not from where it falls among the readings."""
            if len(models):
                for kind, item in models.take(MODEL_INBOX_CAPACITY):
                    model = take_model(kind, item)
                    if model is not None:
                        fuser.add_model(model)

        def follow_members() -> None:
            changed = False
            while True:
                try:
                    kind, key = members.get_nowait()
                except queue.Empty:
                    break
                instance = keys.parse(key).instance
                if kind == zenoh.SampleKind.PUT:
                    live.add(instance)
                else:
                    live.discard(instance)
                changed = True
            if not changed:
                return
            gained, lost = shards.update(live)
            for name in lost:
                publishers.pop(name).undeclare()
                fuser.drop(name)
            for name in gained:
                publish_for(name)
                fuser.own(site.formation_by_name[name])
            intake.own(shards.owned)
            resume(set(gained))
            if gained or lost:
                log.info("fusers %s: took %d formation(s), handed %d over; fusing %d",
                         ", ".join(sorted(live | {config.instance})), len(gained), len(lost),
                         len(shards.owned))
            counters.set("formations_owned", len(shards.owned))

        # Phase 2: continue the tracks the last estimates describe, say that this fuser is
        # ready (the other fusers hand over its share), then fuse, first what came before the
        # model.
        resume(set(shards.owned))
        ready = session.liveliness().declare_token(  # noqa: F841 - undeclared when dropped
            keys.shard(site.site, SERVICE, config.instance))
        counters.set("formations_owned", len(shards.owned))
        log.info("fusing %s", ", ".join(sorted(shards.owned)) or "nothing yet")
        publish(fuser.take(backlog, time.monotonic()))
        counters.set("waiting_for_model", 0)
        next_gauges = time.monotonic() + config.health_period
        while not runtime.stopping:
            started = time.monotonic()
            follow_members()
            take_models()
            pull()
            publish(fuser.take(inbox.take(DRAIN_MAX), started))
            publish(fuser.release_due(started))
            if started >= next_gauges:
                next_gauges = started + config.health_period
                gauges.report()
            collections.tick(started)
            runtime.tick()
            idle = PASS_S - (time.monotonic() - started)
            if idle > 0:
                runtime.wait(idle)
        # Stopping: what has arrived is fused, and the rounds still open or waiting for their
        # attitude are published, as `cofuse track` ends a recording.
        take_models()
        pull()
        publish(fuser.take(inbox.take(len(inbox)), time.monotonic()))
        publish(fuser.flush())
    return 0
