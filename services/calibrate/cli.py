"""Live path-loss calibration: RSS of links of known length in, the current model out.

Collects the readings whose distance is known while the system runs — reference node to
reference node (CalibrationSamples from `cofuse ingest`, ClusterId 0xFC02) and mobile node to
mobile node inside one formation (the `peer` readings of RSS batches, at the rigid distance
between the two nodes' body offsets) — keeping the newest --per-link readings of every link. Once
it holds --min-samples readings it fits the log-distance model (robust fit, one receive offset
per reference node) and refits after every --refit-every new readings.

Each model is published on cofuse/{site}/calibration/model and served there to queries (a
queryable with complete=True), so a fuser that starts long after this service still gets the
current model at once (Zenoh's storage plugin does not run in a Python router). Any Zenoh client
can read it: `get cofuse/{site}/calibration/model`. A model is scheduled: its `valid_from_ns` is
the fit time plus --lead (1 s), and fusers apply it to the beacon rounds from then on, keeping
the previous model until then — so it has reached every fuser before it applies, and `cofuse
track` on a recording of the run switches at the same round as the live fuser did. The model is
also written atomically to --state FILE (the model JSON that `cofuse fuse --model` and `cofuse
track --model` read); a restart publishes that model at once and keeps serving it until enough
new readings arrive.

examples:
  cofuse calibrate --site-config configs/site.toml
  cofuse calibrate --state /var/lib/cofuse/calibration.json --min-samples 500 --max-range 8.1
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
from pathlib import Path

import msgspec

from cofuse.services.calibrate.samples import FitError, FitSettings, SampleStore
from cofuse.services.calibrate.state import default_state_path, load_state, save_state
from cofuse.shared import keys
from cofuse.shared.config import ConfigError, SiteConfig, load_site_config, report_config_error
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import (
    CalibrationSamples,
    MessageError,
    PathLossModelMsg,
    RssBatch,
    decode,
    encode,
)
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    now_ns,
    setup_logging,
    zenoh_settings,
)

log = logging.getLogger("cofuse.calibrate")

SERVICE = "calibrate"
INBOX_CAPACITY = 10_000
POLL_S = 0.02  # the longest a query waits for its answer when the service is idle
# A first fit needs readings at two or more distances. On the simulated demo site (two carts)
# 100 readings take about 2.5 s — one or two RN-to-RN reports and the buddy beacons — and already
# give A within 0.3 dB and n within 0.03; the fuser's error after 3 s was the same as with 200.
DEFAULT_MIN_SAMPLES = 100
DEFAULT_REFIT_EVERY = 500
# 500 readings per link: the newest ~50 s of a 10 Hz buddy link, ~8 min of one RN-to-RN link
# reported once a second in turn by 10 RNs. Bounds memory to (nodes² × 500) readings.
DEFAULT_PER_LINK = 500
# A model applies to the rounds from 1 s after its fit on: far longer than it takes to reach the
# fusers on a building's network (milliseconds), short enough that a refit is soon in use.
DEFAULT_LEAD_S = 1.0

COUNTERS = ("calibration_reports", "rss_batches", "samples", "fits", "fit_failed",
            "models_published", "queries", "malformed")

# Inbox item kinds.
SAMPLES, RSS, QUERY = "samples", "rss", "query"


class CalibrateConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: SiteConfig
    state: Path
    min_samples: int = DEFAULT_MIN_SAMPLES
    refit_every: int = DEFAULT_REFIT_EVERY
    per_link: int = DEFAULT_PER_LINK
    max_range: float | None = None
    offsets: str = "rx"
    lead_ns: int = round(DEFAULT_LEAD_S * 1e9)
    instance: str = "main"
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state", metavar="FILE", type=Path, default=None,
                        help="where the current model is kept across restarts (JSON, written "
                             "atomically; default: $XDG_STATE_HOME/cofuse/calibration-SITE.json)")
    parser.add_argument("--min-samples", metavar="N", type=int, default=DEFAULT_MIN_SAMPLES,
                        help="readings needed before the first fit (default: %(default)s)")
    parser.add_argument("--refit-every", metavar="N", type=int, default=DEFAULT_REFIT_EVERY,
                        help="refit after this many new readings (default: %(default)s)")
    parser.add_argument("--per-link", metavar="N", type=int, default=DEFAULT_PER_LINK,
                        help="newest readings kept per directed link; older ones are forgotten "
                             "(default: %(default)s)")
    parser.add_argument("--max-range", metavar="M", type=float, default=None,
                        help="fit only links up to M metres long, e.g. 8.1 for the paper's "
                             "'Log model (8.1 m)' (default: every link)")
    parser.add_argument("--offsets", choices=("rx", "none"), default="rx",
                        help="rx: fit a receive offset per reference node (radios differ); "
                             "none: one A for every link (default: %(default)s)")
    parser.add_argument("--lead", metavar="S", type=float, default=DEFAULT_LEAD_S,
                        help="a new model applies to the beacon rounds from S seconds after its "
                             "fit on (its valid_from_ns), so that it has reached every fuser "
                             "before it applies; must exceed the time a model takes to reach "
                             "them (default: %(default)s)")
    add_service_arguments(parser, instance="calibration service")


def build_config(args: argparse.Namespace) -> CalibrateConfig:
    site = load_site_config(args.site_config)
    for flag, value in (("--min-samples", args.min_samples), ("--refit-every", args.refit_every),
                        ("--per-link", args.per_link)):
        if value < 1:
            raise ConfigError(f"{flag} must be >= 1, got {value}")
    if args.max_range is not None and not (math.isfinite(args.max_range) and args.max_range > 0):
        raise ConfigError(f"--max-range must be a number of metres > 0, got {args.max_range}")
    if not (math.isfinite(args.lead) and args.lead >= 0):
        raise ConfigError(f"--lead must be a number of seconds >= 0, got {args.lead}")
    return CalibrateConfig(
        zenoh=zenoh_settings(args), site=site,
        state=args.state if args.state is not None else default_state_path(site.site),
        min_samples=args.min_samples, refit_every=args.refit_every, per_link=args.per_link,
        max_range=args.max_range, offsets=args.offsets, lead_ns=round(args.lead * 1e9),
        instance=args.instance,
        health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        config = build_config(args)
        model = load_state(config.state)
    except ConfigError as error:
        return report_config_error(f"cofuse {SERVICE}", error)
    return main(config, model)


def _describe(model: PathLossModelMsg) -> str:
    return (f"A={model.A:.2f} dBm n={model.n:.3f} sigma={model.sigma:.2f} dB from "
            f"{model.n_samples} samples")


def main(config: CalibrateConfig, model: PathLossModelMsg | None) -> int:
    """Run until stopped, starting from `model` (the saved state, or None)."""
    site = config.site
    counters = Counters(COUNTERS)
    store = SampleStore(site, config.per_link, counters)
    fit_settings = FitSettings(max_range=config.max_range, offsets=config.offsets)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        inbox = runtime.watch(Inbox(counters, INBOX_CAPACITY))

        def enqueue(kind: str):
            return lambda sample: inbox.offer_payload(kind, sample)

        model_key = keys.calibration_model(site.site)
        publisher = session.declare_publisher(model_key)
        # A query is kept as it is (it has no payload to speak of): answering it needs the object.
        session.declare_queryable(model_key, lambda query: inbox.offer((QUERY, query)),
                                  complete=True)
        session.declare_subscriber(keys.calibration_samples(site.site), enqueue(SAMPLES))
        session.declare_subscriber(keys.rss(site.site), enqueue(RSS))

        def publish(current: PathLossModelMsg) -> None:
            publisher.put(encode(msgspec.structs.replace(current, t_ns=now_ns())))
            counters.add("models_published")

        if model is not None:
            log.info("publishing the model saved in %s: %s", config.state, _describe(model))
            publish(model)
        fitted_once = False
        while not runtime.stopping:
            try:
                kind, item = inbox.get(timeout=POLL_S)
            except queue.Empty:
                kind = None
            if kind == QUERY:
                counters.add("queries")
                with item:  # finalising the query tells the querier no more replies come
                    if model is not None:
                        item.reply(model_key, encode(msgspec.structs.replace(model, t_ns=now_ns())))
            elif kind == SAMPLES:
                counters.add("calibration_reports")
                try:
                    counters.add("samples", store.add_calibration(
                        decode(CalibrationSamples, item)))
                except MessageError as exc:
                    counters.drop("malformed", str(exc))
            elif kind == RSS:
                counters.add("rss_batches")
                try:
                    counters.add("samples", store.add_peer_readings(decode(RssBatch, item)))
                except MessageError as exc:
                    counters.drop("malformed", str(exc))
            held = len(store)
            counters.set("samples_held", held)
            # The first fit of this run comes as soon as min_samples readings are held (a
            # restart holds none: the saved model is served until then), later ones every
            # refit_every new readings.
            due = config.refit_every if fitted_once else config.min_samples
            if held >= config.min_samples and store.added_since_fit >= due:
                t_ns = now_ns() if model is None else max(now_ns(), model.fitted_at_ns + 1)
                try:
                    fitted = msgspec.structs.replace(store.fit(fit_settings, t_ns),
                                                     valid_from_ns=t_ns + config.lead_ns)
                except FitError as exc:
                    counters.drop("fit_failed", f"{exc}; retrying with more readings")
                else:
                    fitted_once = True
                    model = fitted
                    counters.add("fits")
                    log.info("fitted %s", _describe(model))
                    publish(model)
                    try:
                        save_state(config.state, model)
                    except OSError as exc:
                        counters.drop("state_not_saved", f"{config.state}: {exc}")
            runtime.tick()
    return 0
