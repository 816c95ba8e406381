"""Rerun logger of a running pipeline: the site, every formation's estimate with its uncertainty
and trail, the ground truth where a simulator publishes it, the error over time and the RSS of
every link, all at the time the messages carry (never the wall clock).

Subscribes to cofuse/{site}/estimate/*, cofuse/{site}/truth/*, cofuse/{site}/rss/*/* and
cofuse/{site}/calibration/model (and asks for the current model at start). The viewer layout
(the site beside the error and per-formation RSS plots) is a blueprint sent with the recording.

Sinks (one of):
  --save FILE.rrd    write a recording (`rerun FILE.rrd` opens it; `rerun rrd verify` checks it)
  --connect URL      stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
                     (a Rerun URL; any other --connect value is a Zenoh endpoint)
  --serve            serve a web viewer on http://127.0.0.1:WEB_PORT (bound to 127.0.0.1)
  (none)             start the native viewer, if it is installed and there is a display

and, without Zenoh, `--screenshot RECORDING.rrd IMAGE.png` renders a recording in the real viewer
headless (Vulkan via Mesa's lavapipe works: Debian's mesa-vulkan-drivers and libvulkan1) and
writes the picture, e.g. docs/rerun-demo.png from `cofuse up --rerun-save`.

Malformed messages, and payloads over 64 KiB (before they are decoded), are dropped, counted in
the Health counters and logged once per kind.

examples:
  cofuse viz --site-config configs/site.toml --save out/run.rrd
  cofuse viz --site-config configs/site.toml --serve --web-port 9090
  cofuse viz --screenshot out/demo.rrd docs/rerun-demo.png
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import uuid
from pathlib import Path

import msgspec
import rerun as rr
from cofuse.services.viz.scene import SceneError, SceneLogger, blueprint
from cofuse.services.viz.sinks import (
    DEFAULT_GRPC_PORT,
    DEFAULT_WEB_PORT,
    RERUN_SCHEMES,
    Sink,
    SinkError,
    open_sink,
)
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.inbox import Inbox
from cofuse.shared.messages import (
    Estimate,
    GroundTruth,
    MessageError,
    PathLossModelMsg,
    RssBatch,
    decode,
)
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    run_service,
    setup_logging,
    zenoh_settings,
)
from cofuse.shared.site import Site, load_site

log = logging.getLogger("cofuse.viz")

SERVICE = "viz"
APPLICATION_ID = "cofuse"
INBOX_CAPACITY = 10_000
MAX_PAYLOAD_BYTES = 64 * 1024
"""As the fuser's: no message the logger draws comes near it; a larger payload is dropped
before it is copied or decoded (`oversized`)."""
POLL_S = 0.05
MODEL_QUERY_TIMEOUT_S = 2.0
EXIT_SINK = 2

COUNTERS = ("estimates", "truths", "rss_batches", "models", "malformed", "unknown",
            "wrong_dimension")

# kind of key (shared/keys.py) -> (message type, counter of the messages logged)
ROUTES = {"estimate": (Estimate, "estimates"), "truth": (GroundTruth, "truths"),
          "rss": (RssBatch, "rss_batches"), "calibration_model": (PathLossModelMsg, "models")}


class VizConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: Site
    sink: Sink
    trail_s: float = 10.0
    confidence: float = 0.95
    flush_period_s: float = 0.5
    instance: str = "main"
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sinks = parser.add_argument_group(
        "where the recording goes",
        "one of --save, --connect RERUN_URL, --serve (default: start the native viewer). "
        "--connect takes both kinds of address: a Rerun viewer URL (rerun://, rerun+http://, "
        "rerun+https://, e.g. rerun+http://127.0.0.1:9876/proxy) is where the recording is "
        "streamed; any other value is a Zenoh endpoint").add_mutually_exclusive_group()
    sinks.add_argument("--save", metavar="FILE", type=Path, default=None,
                       help="write the recording to FILE (.rrd)")
    sinks.add_argument("--serve", action="store_true",
                       help="serve a web viewer on 127.0.0.1 (see --web-port, --grpc-port)")
    sinks.add_argument("--screenshot", nargs=2, metavar=("RECORDING", "IMAGE"), type=Path,
                       default=None,
                       help="no Zenoh: render the recording RECORDING (.rrd) in the real viewer, "
                            "headless, and save the picture as IMAGE (.png)")
    parser.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT,
                        help="port of the viewer's gRPC server that --serve or the native viewer "
                             "listens on (default: %(default)s)")
    parser.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT,
                        help="HTTP port of the web viewer of --serve (default: %(default)s)")
    parser.add_argument("--window-size", default="1600x900", metavar="WxH",
                        help="size of the --screenshot picture in points (default: %(default)s)")
    parser.add_argument("--trail", type=float, default=10.0, metavar="SECONDS",
                        help="length of the estimated and true paths drawn behind each "
                             "formation (default: %(default)s)")
    parser.add_argument("--confidence", type=float, default=0.95, metavar="P",
                        help="probability mass inside the drawn covariance ellipse/ellipsoid "
                             "(default: %(default)s)")
    add_service_arguments(parser, instance="logger")


def build_config(args: argparse.Namespace) -> VizConfig:
    site = load_site(args.site_config)
    if not (math.isfinite(args.trail) and args.trail >= 0):
        raise ConfigError(f"--trail must be >= 0 seconds, not {args.trail}")
    if not 0.0 < args.confidence < 1.0:
        raise ConfigError(f"--confidence must lie in (0, 1), not {args.confidence}")
    rerun_urls = [url for url in args.connect if url.startswith(RERUN_SCHEMES)]
    zenoh = msgspec.structs.replace(zenoh_settings(args), connect=tuple(
        endpoint for endpoint in args.connect if endpoint not in rerun_urls))
    if len(rerun_urls) > 1:
        raise ConfigError(f"--connect names {len(rerun_urls)} Rerun viewers; give one")
    if rerun_urls and (args.save is not None or args.serve):
        raise ConfigError("--connect RERUN_URL cannot be combined with --save or --serve")
    if args.save is not None:
        sink = Sink("save", str(args.save))
    elif rerun_urls:
        sink = Sink("connect", rerun_urls[0])
    elif args.serve:
        sink = Sink("serve", grpc_port=args.grpc_port, web_port=args.web_port)
    else:
        sink = Sink("spawn", grpc_port=args.grpc_port)
    return VizConfig(zenoh=zenoh, site=site, sink=sink, trail_s=args.trail,
                     confidence=args.confidence, instance=args.instance,
                     health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    if args.screenshot is not None:
        from cofuse.services.viz.screenshot import ScreenshotConfig, render

        setup_logging(args.log_level)
        recording, image = args.screenshot
        return render(ScreenshotConfig(recording=recording, image=image,
                                       window_size=args.window_size))
    return run_service(args, SERVICE, build_config, main)


def main(config: VizConfig) -> int:
    site = config.site
    counters = Counters(COUNTERS)
    recording = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    recording.set_log_time_enabled(False)  # the timeline is the messages' own time
    try:
        viewer = open_sink(recording, config.sink, blueprint(site))
    except SinkError as error:
        log.error("%s", error)
        return EXIT_SINK
    scene = SceneLogger(recording, site, trail_s=config.trail_s, confidence=config.confidence,
                        flush_period_s=config.flush_period_s)
    handlers = {"estimate": scene.estimate, "truth": scene.truth, "rss": scene.rss,
                "calibration_model": scene.model}
    try:
        scene.log_static()
        with ServiceRuntime(config.zenoh, site.site, SERVICE, config.instance, counters,
                            health_period=config.health_period) as runtime:
            if runtime.session is None:
                return 0
            session = runtime.session
            inbox = runtime.watch(Inbox(counters, INBOX_CAPACITY,
                                        max_payload_bytes=MAX_PAYLOAD_BYTES))

            def enqueue(sample) -> None:
                inbox.offer_payload(str(sample.key_expr), sample)

            def enqueue_reply(reply) -> None:
                if reply.ok is not None:
                    enqueue(reply.ok)

            for key in (keys.estimate(site.site), keys.truth(site.site), keys.rss(site.site),
                        keys.calibration_model(site.site)):
                session.declare_subscriber(key, enqueue)
            session.get(keys.calibration_model(site.site), enqueue_reply,
                        timeout=MODEL_QUERY_TIMEOUT_S)
            log.info("logging site %s to %s", site.site, config.sink.kind)
            while not runtime.stopping:
                try:
                    _log_sample(*inbox.get(timeout=POLL_S), handlers, counters)
                except queue.Empty:
                    scene.flush()  # a quiet moment: send the buffered series to a live viewer
                runtime.tick()
    finally:
        scene.flush()
        recording.flush()
        recording.disconnect()
        if viewer is not None:
            viewer.stop()
    return 0


def _log_sample(key: str, payload: bytes, handlers, counters: Counters) -> None:
    try:
        kind = keys.parse(key).kind
        message_type, counter = ROUTES[kind]
    except (keys.KeyExprError, KeyError):
        counters.drop("unknown", f"a sample on {key} is not one this logger draws")
        return
    try:
        message = decode(message_type, payload)
    except MessageError as exc:
        counters.drop("malformed", str(exc))
        return
    try:
        handlers[kind](message)
    except SceneError as exc:
        counters.drop(exc.reason, str(exc))
        return
    counters.add(counter)
