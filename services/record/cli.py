"""Record a live pipeline's traffic into a recording folder (docs/recording-format.md).

Subscribes, for the site of --site-config, to

  RSS batches            cofuse/{site}/rss/*/*                 -> rss.csv (with beacon_seq)
  calibration samples    cofuse/{site}/calibration/samples/*   -> rss.csv (RN-to-RN rows)
  attitude               cofuse/{site}/attitude/*/*            -> attitude.csv
  ground truth           cofuse/{site}/truth/*                 -> truth.csv
  the path-loss model    cofuse/{site}/calibration/model       -> model.json, model-updates.jsonl
  live estimates         cofuse/{site}/estimate/*              -> estimates.csv (--no-estimates: not)

and writes them with the recording writer: floats exact, every table in time order (rows may
arrive up to --reorder-window out of order, e.g. from several gateways). The current model is
asked for at start (as a fuser does), so a recorder started after `cofuse calibrate` has it;
a model in force before the first RSS batch is the recording's model.json, later refits (and a
first fit scheduled for a later round) go to model-updates.jsonl at the time they were
published, with the `valid_from_ns` from which they apply. The site file itself becomes the
recording's site.toml. `cofuse track REC` then runs the live fuser's code over the recording, and
`cofuse replay REC` publishes it into a pipeline again.

Stops after --duration seconds, or on SIGTERM/Ctrl-C, writing out what it holds and exiting 0.
Malformed messages, or ones naming nodes the site does not have, are dropped, counted in the
Health counters on cofuse/{site}/health/record/{instance} and logged once per kind; so are
payloads over 64 KiB (`oversized`, before they are decoded) and messages stamped too far from
this host's clock (the fuser's rules, shared/clock.py): a model more than a minute ahead or a
year behind (`implausible_model`, or a forged one would shut out every genuine refit), anything
else more than 2 s ahead (`ahead_of_clock`: such a row would be replayed years later and end its
table's reordering) or a year behind (`behind_clock`). --no-clock-check records the replay of an
old recording.

examples:
  cofuse record --out runs/2024-05-02-corridor --site-config configs/site.toml
  cofuse record --out /tmp/rec --duration 60 --no-estimates
"""

from __future__ import annotations

import argparse
import logging
import queue
import time
from pathlib import Path

import msgspec
from cofuse.services.record.recorder import (
    ATTITUDE,
    CALIBRATION,
    COUNTERS,
    ESTIMATE,
    ESTIMATES_FILE,
    MODEL,
    RSS,
    TRUTH,
    EstimateLog,
    Recorder,
)
from cofuse.services.record.sites import recording_site
from cofuse.shared import keys
from cofuse.shared.clock import add_clock_check_argument
from cofuse.shared.config import ConfigError
from cofuse.shared.inbox import Inbox
from cofuse.shared.recording.files import RSS_FILE, SITE_FILE
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    now_ns,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site

log = logging.getLogger("cofuse.record")

SERVICE = "record"
INBOX_CAPACITY = 100_000  # a minute of a large site's traffic, should the disk stall
MAX_PAYLOAD_BYTES = 64 * 1024
"""As the fuser's: a coordinator round of 2 nodes heard by 1 000 RNs is about 20 KiB. A larger
payload is dropped before it is copied or decoded (counted as `oversized`): a well-formed 14 MB
batch would otherwise be written as a million rows."""
POLL_S = 0.05  # the longest the loop waits for a message: bounds the shutdown latency
MODEL_QUERY_TIMEOUT_S = 2.0
MODEL_RETRY_S = 1.0  # ask for the current model this often until one is known
DEFAULT_REORDER_WINDOW_S = 1.0
EXIT_WRITE_FAILED = 1


class RecordConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    out: Path
    duration: float | None = None
    estimates: bool = True
    reorder_window_ns: int = int(DEFAULT_REORDER_WINDOW_S * 1e9)
    instance: str = "main"
    health_period: float = 2.0
    clock_check: bool = True
    """Drop messages stamped too far from this host's clock (recorder.py, shared/clock.py)."""


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="REC",
                        help="recording folder to write (created if needed)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the recording already in --out (default: refuse)")
    parser.add_argument("--duration", type=_seconds, default=None, metavar="S",
                        help="stop after S seconds (default: run until SIGTERM or Ctrl-C)")
    parser.add_argument("--no-estimates", dest="estimates", action="store_false",
                        help=f"do not write the live estimates to {ESTIMATES_FILE} (they are not "
                             "part of the recording format; they let a run be compared with its "
                             "offline tracking or replay)")
    parser.add_argument("--reorder-window", type=_seconds, default=DEFAULT_REORDER_WINDOW_S,
                        metavar="S",
                        help="how far out of time order rows may arrive and still be written "
                             "in order; later ones are dropped and counted (default: "
                             "%(default)s)")
    add_clock_check_argument(parser, "messages (a model: more than a minute ahead, counted as "
                                     "implausible_model)")
    add_service_arguments(parser, instance="recorder")


def build_config(args: argparse.Namespace) -> RecordConfig:
    live = load_site(args.site_config)
    site = recording_site(live, source=f"recorded by `cofuse record` from the live pipeline of "
                                       f"site {live.site!r} ({args.site_config})")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if not args.overwrite and any((out / name).exists() for name in (SITE_FILE, RSS_FILE)):
        raise ConfigError(f"--out {out}: already holds a recording; give --overwrite to replace "
                          "it, or another folder")
    return RecordConfig(zenoh=zenoh_settings(args), site=site, out=out, duration=args.duration,
                        estimates=args.estimates,
                        reorder_window_ns=round(args.reorder_window * 1e9),
                        instance=args.instance, health_period=args.health_period,
                        clock_check=args.clock_check)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def main(config: RecordConfig) -> int:
    site = config.site
    counters = Counters(COUNTERS)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        try:
            return _record(config, runtime, counters)
        except OSError as exc:
            log.error("cannot write the recording in %s: %s", config.out, exc)
            return EXIT_WRITE_FAILED


def _record(config: RecordConfig, runtime: ServiceRuntime, counters: Counters) -> int:
    site = config.site
    session = runtime.session
    inbox = runtime.watch(Inbox(counters, INBOX_CAPACITY, max_payload_bytes=MAX_PAYLOAD_BYTES))

    def enqueue(kind: str):
        return lambda sample: inbox.offer_payload(kind, sample)

    def model_reply(reply) -> None:
        if reply.ok is not None:
            inbox.offer_payload(MODEL, reply.ok)

    with RecordingWriter(config.out, site, beacon_seq=True,
                         reorder_window_ns=config.reorder_window_ns) as writer:
        estimates = EstimateLog(config.out / ESTIMATES_FILE) if config.estimates else None
        recorder = Recorder(writer, counters, estimates,
                            clock=now_ns if config.clock_check else None)
        subscriptions = {RSS: keys.rss(site.site), CALIBRATION: keys.calibration_samples(site.site),
                         ATTITUDE: keys.attitude(site.site), TRUTH: keys.truth(site.site),
                         MODEL: keys.calibration_model(site.site)}
        if estimates is not None:
            subscriptions[ESTIMATE] = keys.estimate(site.site)
        for kind, key in subscriptions.items():
            session.declare_subscriber(key, enqueue(kind))
        log.info("recording site %s into %s", site.site, config.out)

        started = time.monotonic()
        deadline = None if config.duration is None else started + config.duration
        next_query = started
        while not runtime.stopping:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if recorder.model is None and now >= next_query:
                session.get(keys.calibration_model(site.site), model_reply,
                            timeout=MODEL_QUERY_TIMEOUT_S)
                next_query = now + MODEL_RETRY_S
            try:
                kind, payload = inbox.get(timeout=POLL_S)
            except queue.Empty:
                pass
            else:
                recorder.take(kind, payload)
            runtime.tick()
        # Write what already arrived; whatever comes after the stop is not part of the run.
        for kind, payload in inbox.take(len(inbox)):
            recorder.take(kind, payload)
        if estimates is not None:
            estimates.close()
    totals = counters.snapshot()
    log.info("wrote %s: %d RSS rows from %d batches, %d attitude samples, %d truth samples, "
             "%d model(s), %d estimates", config.out, totals.get("rss_rows", 0),
             totals.get("rss_batches", 0), totals.get("attitude_samples", 0),
             totals.get("truth_samples", 0), totals.get("models", 0),
             estimates.rows if estimates is not None else 0)
    return 0
