"""Replay a recording into a live pipeline, on the keys and as the messages that ingest, the
attitude publishers, the calibration service and the simulators use, so that `cofuse fuse` and
`cofuse viz` run on recorded data.

Publishes, with the recorded timestamps (docs/record-replay.md has the details):

  RSS batches          cofuse/{site}/rss/{formation}/{gateway}     (rss.csv, MN <-> RN rows)
  calibration samples  cofuse/{site}/calibration/samples/{gateway} (rss.csv, RN <-> RN rows)
  attitude             cofuse/{site}/attitude/{formation}/{node}   (attitude.csv)
  ground truth         cofuse/{site}/truth/{formation}             (truth.csv)
  the path-loss model  cofuse/{site}/calibration/model             (model.json, then each of
                       model-updates.jsonl at its time; also answered to queries, so a fuser
                       started during the replay gets the current model at once)

paced by the recorded times: the messages of the recording's second s go out s / --speed seconds
after the start. `--speed max` (or 0) publishes as fast as the network takes them, in the same
order. The model is published first and --lead-in seconds before the first reading, so fusers
already running have it in time. Any recording in the open format works: one made by
`cofuse record`, by `cofuse import`, or by hand. Exits 0 at the end of the recording (or, with
--loop, on SIGTERM/Ctrl-C).

The site is the recording's own unless --site-config names a live site file, which must then have
the recording's reference nodes (same positions and heights) and formations (same nodes, body
offsets and heights); its site name is used. A recording's site.toml is itself a site file that
`cofuse fuse` and `cofuse viz` read; --export-site writes it with the replay's gateway.

examples:
  cofuse replay runs/corridor                       # in real time, into the default router
  cofuse replay runs/corridor --speed 10 --loop
  cofuse replay rec/robot --export-site robot-site.toml && cofuse fuse --site-config robot-site.toml --model model.json &
  cofuse replay rec/robot --site-config robot-site.toml --speed max
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh
from cofuse.services.record.sites import check_compatible, replay_site
from cofuse.services.replay.stream import (
    MODEL,
    Event,
    LoopPlan,
    ReplayStream,
    build_stream,
)
from cofuse.shared import keys
from cofuse.shared.config import ConfigError, report_config_error
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import PathLossModelMsg, encode
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    setup_logging,
    zenoh_settings,
)
from cofuse.shared.site import load_site, write_site

log = logging.getLogger("cofuse.replay")

SERVICE = "replay"
EXIT_INPUT = 2
DEFAULT_GATEWAY = "replay"
DEFAULT_LEAD_IN_S = 1.0
LOOP_PAUSE_S = 1.0  # wall time between laps of --loop
QUERY_CAPACITY = 1000  # model queries waiting for an answer; a late joiner sends one
POLL_S = 0.05  # the longest the loop sleeps: bounds the query-answer and shutdown latency
BEHIND_S = 0.1  # a message published this much after its time counts as behind schedule
PUBLISHED = {"rss": "rss_batches", "calibration": "calibration_reports",
             "attitude": "attitude_samples", "truth": "truth_samples", "model": "models"}
COUNTERS = (*PUBLISHED.values(), "laps", "queries", "behind_schedule")


@dataclass(frozen=True)
class ReplayConfig:
    zenoh: ZenohSettings
    recording: Path
    stream: ReplayStream
    speed: float
    """Recorded seconds per wall second; math.inf publishes as fast as possible."""
    loop: bool = False
    lead_in: float = DEFAULT_LEAD_IN_S
    instance: str = "main"
    health_period: float = 2.0


def _speed(text: str) -> float:
    if text.strip().lower() == "max":
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or `max`, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0 or `max`, got {text!r}")
    return math.inf if value == 0 else value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="REC",
                        help="recording folder (docs/recording-format.md)")
    parser.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                        help="replay X times faster than recorded; 0 or `max`: as fast as "
                             "possible, in order (default: 1, real time)")
    parser.add_argument("--loop", action="store_true",
                        help="start over at the end until stopped; each lap's times and beacon "
                             "numbers move on, so a fuser takes every lap as new readings")
    parser.add_argument("--site-config", metavar="FILE", type=Path, default=None,
                        help="live site file to publish into (default: the recording's own "
                             "site); it must describe the recording's nodes")
    parser.add_argument("--gateway", default=DEFAULT_GATEWAY, metavar="NAME",
                        help="gateway name in the RSS and calibration keys (the recording format "
                             "does not keep the gateway; default: %(default)s)")
    parser.add_argument("--no-model", dest="models", action="store_false",
                        help="publish no path-loss model (e.g. when a live `cofuse calibrate` "
                             "fits one from the replayed calibration samples)")
    parser.add_argument("--lead-in", type=_seconds, default=DEFAULT_LEAD_IN_S, metavar="S",
                        help="wall seconds between publishing the model and the first reading "
                             "(default: %(default)s)")
    parser.add_argument("--export-site", type=Path, default=None, metavar="FILE",
                        help="write the recording's site as a live site file with --gateway as "
                             "its gateway, for `cofuse fuse/viz --site-config`, and exit "
                             "without replaying")
    add_service_arguments(parser, site_config=False, instance="replay")


def build_config(args: argparse.Namespace) -> ReplayConfig:
    recording = load_recording(args.recording)
    site = recording.site.site
    if args.site_config is not None:
        live = load_site(args.site_config)
        check_compatible(recording.site, live, args.site_config)
        site = live.site
    try:
        keys.check_chunk(args.gateway, "--gateway")
    except keys.KeyExprError as exc:
        raise ConfigError(str(exc)) from None
    stream = build_stream(recording, site, args.gateway, models=args.models)
    if not stream.events:
        raise ConfigError(f"{args.recording}: the recording holds nothing to publish")
    return ReplayConfig(zenoh=zenoh_settings(args), recording=args.recording, stream=stream,
                        speed=args.speed, loop=args.loop, lead_in=args.lead_in,
                        instance=args.instance, health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        if args.export_site is not None:
            return export_site(args.recording, args.export_site, args.gateway)
        config = build_config(args)
    except RecordingError as exc:
        print(f"cofuse {SERVICE}: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except ConfigError as error:
        return report_config_error(f"cofuse {SERVICE}", error)
    return main(config)


def export_site(recording: Path, out: Path, gateway: str) -> int:
    site = replay_site(load_recording(recording).site, gateway)
    write_site(site, out, comment=f"Live site file for the recording {recording}, written by "
                                  "`cofuse replay --export-site`.")
    print(f"wrote the live site file {out} for {recording}")
    return 0


class _Replay:
    """Publishing, pacing and answering model queries on one session."""

    def __init__(self, config: ReplayConfig, runtime: ServiceRuntime, counters: Counters) -> None:
        self.config = config
        self.runtime = runtime
        self.counters = counters
        self.session: zenoh.Session = runtime.session
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.queries: Inbox = runtime.watch(Inbox(counters, QUERY_CAPACITY, name="queries"))
        self.model: PathLossModelMsg | None = config.stream.initial_model
        if config.stream.initial_model is not None or any(
                e.kind == MODEL for e in config.stream.events):
            self.session.declare_queryable(config.stream.model_key, self.queries.offer,
                                           complete=True)

    def publish(self, event: Event) -> None:
        publisher = self.publishers.get(event.key)
        if publisher is None:
            # BLOCK: at --speed max the network's queues fill; wait instead of dropping.
            publisher = self.session.declare_publisher(
                event.key, congestion_control=zenoh.CongestionControl.BLOCK)
            self.publishers[event.key] = publisher
        publisher.put(encode(event.message))
        self.counters.add(PUBLISHED[event.kind])
        if event.kind == MODEL:
            self.model = event.message

    def wait_until(self, due: float) -> bool:
        """Answer model queries until monotonic time `due`; False if stopped first."""
        while not self.runtime.stopping:
            remaining = due - time.monotonic()
            try:
                query = (self.queries.get_nowait() if remaining <= 0
                         else self.queries.get(timeout=min(remaining, POLL_S)))
            except queue.Empty:
                if remaining <= 0:
                    self.runtime.tick()
                    return True
                continue
            self.answer(query)
        return False

    def answer(self, query: zenoh.Query) -> None:
        self.counters.add("queries")
        with query:  # finalising the query tells the querier no more replies come
            if self.model is not None:
                query.reply(self.config.stream.model_key, encode(self.model))

    def lap(self, lap: int, plan: LoopPlan) -> bool:
        """Publish every event of lap `lap` on time; False if stopped first."""
        stream, speed = self.config.stream, self.config.speed
        start = time.monotonic()
        for event in stream.events:
            due = start + (event.t_ns - stream.t_first) / 1e9 / speed
            if not self.wait_until(due):
                return False
            if time.monotonic() - due > BEHIND_S:
                self.counters.add("behind_schedule")
            self.publish(plan.shift(event, lap))
        return True


def main(config: ReplayConfig) -> int:
    stream = config.stream
    counters = Counters(COUNTERS)
    for reason, n in stream.skipped.items():
        counters.drop(reason, "the live wire has no message for these recorded items", n=n)
    with ServiceRuntime(config.zenoh, stream.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        replay = _Replay(config, runtime, counters)
        plan = LoopPlan.of(stream)
        span = (stream.t_last - stream.t_first) / 1e9
        log.info("replaying %s into site %s: %d RSS batches, %d attitude samples, %d truth "
                 "samples over %.1f s of recording at %s", config.recording, stream.site,
                 stream.count("rss"), stream.count("attitude"), stream.count("truth"), span,
                 "full speed" if math.isinf(config.speed) else f"{config.speed:g}x")
        lap = 0
        while True:
            if stream.initial_model is not None:
                replay.publish(Event(stream.t_first, MODEL, stream.model_key,
                                     plan.shift_message(stream.initial_model, MODEL, lap)))
            lead_in = config.lead_in if lap == 0 else LOOP_PAUSE_S
            if not replay.wait_until(time.monotonic() + lead_in) or not replay.lap(lap, plan):
                break
            counters.add("laps")
            if not config.loop:
                break
            lap += 1
        log.info("replayed %d lap(s) of %s", counters["laps"], config.recording)
    return 0
