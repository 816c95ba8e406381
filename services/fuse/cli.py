"""Cooperative EKF of a site's formations: RSS batches and attitude in, fused positions out.

Subscribes to the RSS batches of its formations (cofuse/{site}/rss/{formation}/*), their nodes'
attitude (cofuse/{site}/attitude/{formation}/*) and the calibration model
(cofuse/{site}/calibration/model, queried at start so that a fuser started long after
`cofuse calibrate` has the current model at once). It groups each formation's batches into beacon
rounds, holds each round until every IMU of the formation has reported a sample at or after the
round's time, takes each node's attitude nearest in time among the two samples bracketing it
(within --max-attitude-age, else the estimate is flagged `attitude_stale`), advances the track by
the time between rounds' timestamps, fuses the round with the batched EKF and publishes one
Estimate on cofuse/{site}/estimate/{formation} per round. A round waits for its attitude until
the newest attitude sample of any node is --max-attitude-age past it (that node's IMU went
quiet), or for as long in wall time when no IMU reports at all. A model applies to the rounds
from its `valid_from_ns` on (the calibration service schedules each refit a second ahead), so
the estimates depend on message times only, and `cofuse track` on a recording of the same
traffic reproduces them (docs/record-replay.md).

Batches of a round already fused, or older than the formation's last update, are dropped and
counted; so are malformed payloads, which never reach the filter. Until a model is known (from
`cofuse calibrate`, or --model FILE) the newest 10 000 batches and attitude samples are kept
(`waiting_for_model`; older ones are dropped, batches counted as `no_model_yet`); the rounds
before the first model's `valid_from_ns` are dropped as `rounds_before_model`. On SIGTERM or
Ctrl-C it fuses what it has received and the rounds still open or waiting, publishes their
estimates, and exits.

Filter settings come from --service-config FILE (TOML: q, robust, huber_k, gate_probability,
max_attitude_age, epoch_timeout; unknown keys are an error), each overridden by its flag.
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

from cofuse.services.fuse.current_model import CurrentModel
from cofuse.services.fuse.settings import FuseSettings, load_settings
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import PathLossModelMsg, encode
from cofuse.shared.recording import RecordingError, load_model
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    offer,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import Formation, Site, load_site

log = logging.getLogger("cofuse.fuse")

SERVICE = "fuse"
INBOX_CAPACITY = 10_000  # 10 s of 10 Hz beacons from 50 two-node formations
POLL_S = 0.02  # the longest the loop sleeps: bounds the idle-flush and shutdown latency
DRAIN_MAX = 1000
BACKLOG = INBOX_CAPACITY  # messages kept while no model is known (see phase 1)
MODEL_QUERY_TIMEOUT_S = 2.0
MODEL_RETRY_S = 1.0  # while no model is known, ask again this often (a calibration service
# started later publishes on its own, but a put racing the fuser's subscription can be missed)

COUNTERS = ("batches", "attitude_samples", "models", "epochs", "estimates", "attitude_stale",
            "dropped_late", "future_timestamp", "diverged", "malformed", "no_model_yet",
            "rounds_before_model", "models_late")

# Inbox item kinds.
RSS, ATTITUDE, MODEL, MODEL_REPLY = "rss", "attitude", "model", "model_reply"


class FuseConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    formations: tuple[str, ...]
    """Formations this fuser runs (all of the site's when every one is listed)."""
    settings: FuseSettings
    model: PathLossModelMsg | None
    """A pinned model (--model FILE); None follows the calibration service."""
    instance: str = "main"
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--formation", metavar="NAME", action="append", default=[],
                        help="run this formation of the site file (repeatable; default: all). "
                             "Split a large site over several fusers with distinct --instance")
    parser.add_argument("--model", metavar="FILE", type=Path, default=None,
                        help="use this path-loss model (JSON, as `cofuse calibrate-offline` "
                             "writes and `cofuse calibrate --state` keeps) and ignore the "
                             "calibration service's")
    parser.add_argument("--service-config", metavar="FILE", type=Path, default=None,
                        help="TOML file of filter settings (q, robust, huber_k, gate_probability, "
                             "max_attitude_age, epoch_timeout); flags below override it")
    parser.add_argument("--q", type=float, default=None, metavar="M2/S3",
                        help="white-noise acceleration intensity of the constant-velocity motion "
                             "model (default 0.05, for people walking at about 0.5 m/s)")
    parser.add_argument("--robust", choices=("none", "huber", "gate"), default=None,
                        help="update: none (plain EKF), huber (IRLS re-weighting of outlying "
                             "readings) or gate (χ² NIS gate drops them); default huber")
    parser.add_argument("--max-attitude-age", type=float, default=None, metavar="S",
                        help="an attitude sample further than S seconds from a round is stale: "
                             "the last known one is used and the estimate flagged; a round "
                             "waits for its IMUs' next samples until another IMU's sample is S "
                             "seconds past it, or S seconds of wall time when no IMU reports "
                             "(default 0.5)")
    parser.add_argument("--epoch-timeout", type=float, default=None, metavar="S",
                        help="fuse an incomplete round after S seconds without a batch of its "
                             "formation (default 0.25)")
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
    settings = load_settings(args.service_config, {
        "q": args.q, "robust": args.robust, "max_attitude_age": args.max_attitude_age,
        "epoch_timeout": args.epoch_timeout})
    model = None
    if args.model is not None:
        try:
            model = load_model(args.model)
        except RecordingError as exc:
            raise ConfigError(str(exc)) from None
    return FuseConfig(zenoh=zenoh_settings(args), site=site, formations=formations,
                      settings=settings, model=model, instance=args.instance,
                      health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def _describe(model: PathLossModelMsg) -> str:
    return (f"{model.kind} A={model.A:.2f} dBm n={model.n:.3f} sigma={model.sigma:.2f} dB "
            f"from {model.n_samples} samples")


def _drain(inbox: queue.Queue, limit: int = DRAIN_MAX) -> list[tuple[str, object]]:
    """What the inbox holds (up to `limit` items), waiting up to POLL_S for the first: the
    per-pass work (idle flush, health) then costs once per burst, not once per sample."""
    try:
        items = [inbox.get(timeout=POLL_S)]
    except queue.Empty:
        return []
    while len(items) < limit:
        try:
            items.append(inbox.get_nowait())
        except queue.Empty:
            break
    return items


def main(config: FuseConfig) -> int:
    site = config.site
    formations: list[Formation] = [site.formation_by_name[name] for name in config.formations]
    every_formation = len(formations) == len(site.formations)
    counters = Counters(COUNTERS)
    current = CurrentModel(counters, config.model)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        inbox: queue.Queue = queue.Queue(maxsize=INBOX_CAPACITY)

        def enqueue(kind: str):
            return lambda item: offer(inbox, (kind, item), counters)

        chunks = [keys.ANY] if every_formation else [f.name for f in formations]
        for chunk in chunks:
            session.declare_subscriber(keys.rss(site.site, chunk), enqueue(RSS))
            session.declare_subscriber(keys.attitude(site.site, chunk), enqueue(ATTITUDE))
        model_key = keys.calibration_model(site.site)
        if current.model is None:
            session.declare_subscriber(model_key, enqueue(MODEL))
        publishers = {f.name: session.declare_publisher(keys.estimate(site.site, f.name))
                      for f in formations}

        def ask_for_model() -> None:
            session.get(model_key, enqueue(MODEL_REPLY), timeout=MODEL_QUERY_TIMEOUT_S)

        def take_model(kind: str, item: object) -> PathLossModelMsg | None:
            if kind == MODEL_REPLY:
                item = item.ok  # a Reply: its sample, or None for an error reply
                if item is None:
                    counters.drop("model_query_errors", "the calibration service answered with "
                                                        "an error")
                    return None
            model = current.offer(item.payload)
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
            # One at a time: the batches after the model's arrival are for the filter.
            for kind, value in _drain(inbox, limit=1):
                if kind in (MODEL, MODEL_REPLY):
                    take_model(kind, value)
                    continue
                if not backlog:
                    log.warning("no path-loss model yet: start `cofuse calibrate` or give "
                                "--model FILE; the newest %d messages are kept for it", BACKLOG)
                backlog.append((kind, value))
                if len(backlog) > BACKLOG:
                    if backlog.popleft()[0] == RSS:
                        counters.add("batches")
                        counters.drop("no_model_yet", "no path-loss model came in time")
                    else:
                        counters.add("attitude_samples")
                counters.set("waiting_for_model", len(backlog))
            runtime.tick()
        if runtime.stopping:
            return 0
        if current.pinned:
            log.info("using the model given by --model: %s", _describe(current.model))

        from cofuse.services.fuse.fusion import Fuser  # the numerical stack, see phase 1

        fuser = Fuser(site, formations, config.settings, current.model, counters,
                      from_start=current.pinned)
        log.info("fusing %s", ", ".join(config.formations))

        def publish(estimates) -> None:
            for estimate in estimates:
                publishers[estimate.formation].put(encode(estimate))
                counters.add("estimates")

        def take(items: list[tuple[str, object]], now: float) -> None:
            for kind, value in items:
                if kind == RSS:
                    publish(fuser.rss(value.payload, now))
                elif kind == ATTITUDE:
                    publish(fuser.attitude_sample(value.payload, now))
                else:
                    model = take_model(kind, value)
                    if model is not None:
                        fuser.add_model(model)

        # Phase 2: fuse, first what came before the model.
        take(list(backlog), time.monotonic())
        counters.set("waiting_for_model", 0)
        while not runtime.stopping:
            items = _drain(inbox)
            now = time.monotonic()
            take(items, now)
            publish(fuser.release_due(now))
            runtime.tick()
        # Stopping: what has arrived is fused, and the rounds still open or waiting for their
        # attitude are published, as `cofuse track` ends a recording.
        take([inbox.get_nowait() for _ in range(inbox.qsize())], time.monotonic())
        publish(fuser.flush())
    return 0
