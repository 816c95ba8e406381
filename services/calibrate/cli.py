"""Live path-loss calibration: RSS of links of known length in, the current model out.

Collects the readings whose distance is known while the system runs — reference node to
reference node (CalibrationSamples from `cofuse ingest`, ClusterId 0xFC02) and mobile node to
mobile node inside one formation (the `peer` readings of RSS batches, at the rigid distance
between the two nodes' body offsets) — keeping the newest --per-link readings of every link. Once
it holds --min-samples readings it fits the log-distance model (robust fit, one receive offset
per reference node) and refits each time the readings have doubled since the last fit (its
standard errors fall as 1/sqrt(readings)), then after every --refit-every new readings.

Each model is published on cofuse/{site}/calibration/model and served there to queries (a
queryable with complete=True), so a fuser that starts long after this service still gets the
current model at once (Zenoh's storage plugin does not run in a Python router). Any Zenoh client
can read it: `get cofuse/{site}/calibration/model`. A model is scheduled: its `valid_from_ns` is
the fit time plus --lead (1 s), and fusers apply it to the beacon rounds from then on, keeping
the previous model until then — so it has reached every fuser before it applies, and `cofuse
track` on a recording of the run switches at the same round as the live fuser did.

Readings nobody measured cannot take the model over: a payload over 16 KiB is dropped before it
is decoded (`oversized`); a message from a gateway the site file does not list, a distance that
is not the surveyed one, a link given twice in one message, more than --link-rate readings a
second from one gateway on one link, or a time more than a minute ahead of (a year behind) this
host's clock is dropped and counted by reason; the fit is robust (a reading more than 4.7 robust
standard deviations off the curve has no weight); a reading that jumps away from its link's
recent ones flags its receiving node in the log (`rss_jumps`, `jumping_nodes`). A refit that
fails keeps the last good model. samples.py has the details.

State: the model is written atomically to --state FILE (the model JSON that `cofuse fuse
--model` and `cofuse track --model` read), and the readings held beside it (calibration.json ->
calibration.samples.json) at every fit and on the way out. A restart publishes the saved model
at once, puts the readings back and refits after --refit-every new ones, so the restarted
service never replaces its model with one fitted on fewer readings. A state file that is empty,
truncated or otherwise unusable is renamed FILE.corrupt-TIMESTAMP, logged, and the service
starts without it; temporary files a killed write left behind are removed (state.py).

examples:
  cofuse calibrate --site-config configs/site.toml
  cofuse calibrate --state /var/lib/cofuse/calibration.json --min-samples 500 --max-range 8.1
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import time
from pathlib import Path

import msgspec
import zenoh
from cofuse.services.calibrate.samples import (
    DEFAULT_LINK_RATE,
    FitError,
    FitSettings,
    SampleStore,
)
from cofuse.services.calibrate.state import (
    LoadedState,
    default_state_path,
    load_state,
    save_state,
)
from cofuse.shared import keys
from cofuse.shared.clock import MAX_AHEAD_NS, NS_PER_S, check_time
from cofuse.shared.config import ConfigError, report_config_error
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
from cofuse.shared.site import Site, load_site

log = logging.getLogger("cofuse.calibrate")

SERVICE = "calibrate"
MAX_PAYLOAD_BYTES = 16 * 1024
"""A report is one MT frame's readings (a frame is at most 256 bytes: under 100 readings, about
3 KiB as a message) and an RSS batch one beacon's; 16 KiB is five times the largest either can
be. A bigger payload is dropped in the receive callback, before it is copied or decoded."""
INBOX_CAPACITY = 2_000
"""About 20 s of the demo site's traffic; with MAX_PAYLOAD_BYTES, at most 32 MiB of payloads."""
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
# Fusers drop a model whose valid_from_ns is more than MAX_AHEAD_NS ahead of their clock; half
# of that is left for the clocks of this host and theirs to differ.
MAX_LEAD_S = MAX_AHEAD_NS / NS_PER_S / 2

COUNTERS = ("calibration_reports", "rss_batches", "samples", "fits", "fit_failed",
            "models_published", "queries", "malformed", "oversized")

# Inbox item kinds.
SAMPLES, RSS, QUERY = "samples", "rss", "query"


class CalibrateConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    state: Path
    min_samples: int = DEFAULT_MIN_SAMPLES
    refit_every: int = DEFAULT_REFIT_EVERY
    per_link: int = DEFAULT_PER_LINK
    link_rate: float = DEFAULT_LINK_RATE
    max_range: float | None = None
    offsets: str = "rx"
    lead_ns: int = round(DEFAULT_LEAD_S * 1e9)
    instance: str = "main"
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state", metavar="FILE", type=Path, default=None,
                        help="where the current model is kept across restarts (JSON, written "
                             "atomically; the readings go beside it, NAME.json -> "
                             "NAME.samples.json; an unusable file is renamed FILE.corrupt-TIME "
                             "and the service starts without it; default: "
                             "$XDG_STATE_HOME/cofuse/calibration-SITE.json)")
    parser.add_argument("--min-samples", metavar="N", type=int, default=DEFAULT_MIN_SAMPLES,
                        help="readings needed before the first fit (default: %(default)s)")
    parser.add_argument("--refit-every", metavar="N", type=int, default=DEFAULT_REFIT_EVERY,
                        help="refit after this many new readings (sooner while the model has "
                             "fewer readings: once they have doubled); after a restart, the saved "
                             "model is replaced only by a fit on at least as many readings "
                             "(default: %(default)s)")
    parser.add_argument("--per-link", metavar="N", type=int, default=DEFAULT_PER_LINK,
                        help="newest readings kept per directed link; older ones are forgotten "
                             "(default: %(default)s)")
    parser.add_argument("--link-rate", metavar="HZ", type=float, default=DEFAULT_LINK_RATE,
                        help="most readings a second one gateway may add to one link (a burst "
                             "of 2 above it is taken); faster ones are dropped as "
                             "rate_limited, so a flood cannot outweigh the readings held "
                             "(default: %(default)s, twice the 10 Hz beacons)")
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
                             f"them, and be at most {MAX_LEAD_S:g} s, since fusers drop a model "
                             "whose times are more than a minute ahead of their clock "
                             "(default: %(default)s)")
    add_service_arguments(parser, instance="calibration service")


def build_config(args: argparse.Namespace) -> CalibrateConfig:
    site = load_site(args.site_config)
    for flag, value in (("--min-samples", args.min_samples), ("--refit-every", args.refit_every),
                        ("--per-link", args.per_link)):
        if value < 1:
            raise ConfigError(f"{flag} must be >= 1, got {value}")
    if not (math.isfinite(args.link_rate) and args.link_rate > 0):
        raise ConfigError(f"--link-rate must be a number of readings a second > 0, got "
                          f"{args.link_rate}")
    if args.max_range is not None and not (math.isfinite(args.max_range) and args.max_range > 0):
        raise ConfigError(f"--max-range must be a number of metres > 0, got {args.max_range}")
    if not (math.isfinite(args.lead) and 0 <= args.lead <= MAX_LEAD_S):
        raise ConfigError(f"--lead must be a number of seconds from 0 to {MAX_LEAD_S:g}, got "
                          f"{args.lead}")
    return CalibrateConfig(
        zenoh=zenoh_settings(args), site=site,
        state=args.state if args.state is not None else default_state_path(site.site),
        min_samples=args.min_samples, refit_every=args.refit_every, per_link=args.per_link,
        link_rate=args.link_rate, max_range=args.max_range, offsets=args.offsets,
        lead_ns=round(args.lead * 1e9), instance=args.instance,
        health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        config = build_config(args)
        state = load_state(config.state, now_ns())
    except ConfigError as error:
        return report_config_error(f"cofuse {SERVICE}", error)
    return main(config, state)


def _describe(model: PathLossModelMsg) -> str:
    return (f"A={model.A:.2f} dBm n={model.n:.3f} sigma={model.sigma:.2f} dB from "
            f"{model.n_samples} samples")


def fit_due(store: SampleStore, model: PathLossModelMsg | None,
            restored: PathLossModelMsg | None, config: CalibrateConfig) -> bool:
    """Whether to fit now: the first fit once min_samples readings are held (and as many are
    new since the last attempt), later ones once the readings have doubled since the model's
    fit, then every refit_every new readings — but a model saved before a restart (`restored`,
    while it is still the current one) gives way only to a fit on as many readings as it had (or
    as the store can hold).

    Why doubling: a fit's standard errors fall as 1/sqrt(readings), so a first model on 100
    readings has about twice the error of one on 400 (n off by about 0.1 against 0.05 in the
    paper's corridor). Refitting at 100, 200, 400, ... readings replaces the roughest models
    within seconds instead of keeping the first one until refit_every more readings came."""
    held = len(store)
    if held < config.min_samples:
        return False
    if model is None:
        return store.added_since_fit >= config.min_samples
    if store.added_since_fit < min(config.refit_every, max(model.n_samples, 1)):
        return False
    return model is not restored or held >= min(restored.n_samples, store.capacity)


def main(config: CalibrateConfig, state: LoadedState) -> int:
    """Run until stopped, starting from `state` (what was saved, possibly nothing)."""
    site = config.site
    counters = Counters(COUNTERS)
    counters.add("state_set_aside", len(state.set_aside))
    store = SampleStore(site, config.per_link, counters, link_rate=config.link_rate)
    model = restored = state.model
    if state.samples is not None:
        put_back = store.restore(state.samples)
        log.info("put back %d readings saved beside %s", put_back, config.state)
        if model is None:  # readings without a model: they count towards the first fit
            store.added_since_fit = put_back
    fit_settings = FitSettings(max_range=config.max_range, offsets=config.offsets)
    with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                        health_period=config.health_period) as runtime:
        if runtime.session is None:
            return 0
        session = runtime.session
        inbox = runtime.watch(Inbox(counters, INBOX_CAPACITY))

        def receive(kind: str):
            def on_sample(sample: zenoh.Sample) -> None:
                # Bytes, not the Sample, go to the inbox (a Sample holds its receive buffer),
                # and only payloads a message can be.
                size = len(sample.payload)
                if size > MAX_PAYLOAD_BYTES:
                    counters.drop("oversized", f"{size} bytes on {sample.key_expr}; the limit "
                                               f"is {MAX_PAYLOAD_BYTES}")
                    return
                data = sample.payload.to_bytes()
                inbox.offer((kind, data, time.monotonic()), len(data))
            return on_sample

        model_key = keys.calibration_model(site.site)
        publisher = session.declare_publisher(model_key)
        session.declare_queryable(
            model_key, lambda query: inbox.offer((QUERY, query, None)), complete=True)
        session.declare_subscriber(keys.calibration_samples(site.site), receive(SAMPLES))
        session.declare_subscriber(keys.rss(site.site), receive(RSS))

        def publish(current: PathLossModelMsg) -> None:
            publisher.put(encode(msgspec.structs.replace(current, t_ns=now_ns())))
            counters.add("models_published")

        def save(current: PathLossModelMsg | None) -> None:
            try:
                save_state(config.state, current, store.snapshot())
            except OSError as exc:
                counters.drop("state_not_saved", f"{config.state}: {exc}")

        if model is not None:
            log.info("publishing the model saved in %s: %s", config.state, _describe(model))
            publish(model)
        while not runtime.stopping:
            try:
                kind, item, received_s = inbox.get(timeout=POLL_S)
            except queue.Empty:
                kind = None
            if kind == QUERY:
                counters.add("queries")
                with item:  # finalising the query tells the querier no more replies come
                    if model is not None:
                        item.reply(model_key, encode(msgspec.structs.replace(model, t_ns=now_ns())))
            elif kind == SAMPLES:
                counters.add("calibration_reports")
                report = _decode(CalibrationSamples, item, counters)
                if report is not None:
                    counters.add("samples", store.add_calibration(report, received_s))
            elif kind == RSS:
                counters.add("rss_batches")
                batch = _decode(RssBatch, item, counters)
                if batch is not None:
                    counters.add("samples", store.add_peer_readings(batch, received_s))
            counters.set("samples_held", len(store))
            if fit_due(store, model, restored, config):
                t_ns = now_ns() if model is None else max(now_ns(), model.fitted_at_ns + 1)
                try:
                    fitted = msgspec.structs.replace(store.fit(fit_settings, t_ns),
                                                     valid_from_ns=t_ns + config.lead_ns)
                except FitError as exc:
                    counters.drop("fit_failed", f"{exc}; keeping the last good model and "
                                                "retrying with more readings")
                else:
                    model = fitted
                    counters.add("fits")
                    log.info("fitted %s", _describe(model))
                    publish(model)
                    save(model)
            runtime.tick()
        if len(store):
            save(None)  # the readings since the last fit, for the next start
    return 0


def _decode(message_type, payload: bytes, counters: Counters):
    """The message, or None when it is malformed or its time implausible (counted)."""
    try:
        message = decode(message_type, payload)
    except MessageError as exc:
        counters.drop("malformed", str(exc))
        return None
    problem = check_time(message.t_ns, now_ns())
    if problem is not None:
        counters.drop("implausible_time", f"a {message_type.__name__} whose `t_ns` is {problem}")
        return None
    return message
