"""Every running service of a site, with its health counters, in one table.

Every cofuse service declares the liveliness token cofuse/{site}/alive/{service}/{instance} while
it runs and publishes its Health counters on cofuse/{site}/health/{service}/{instance} every
--health-period (2 s by default). `cofuse status` joins the site's router as a client, lists
the tokens and takes the newest Health of each service, then prints a line per service:

  state    alive      the token is up and a Health arrived within --stale seconds
           no health  the token is up, no Health has arrived yet
           stale      the token is up, no Health for more than --stale seconds (hung, cut off)
           gone       a Health arrived but the token is gone (stopped, died or unreachable)
  up       how long the process has been running (from its Health)
  health   seconds since its newest Health arrived
  counters its Health counters, those that are not 0 (--zeros: all of them)

Without --watch it waits until every service with a token has reported, at most --wait seconds,
prints the table once and exits 0 when every service is alive with fresh Health, 1 when one is
marked or none is found (or no router answers); 2 for a bad option or site file. With --watch S
it waits for the router, redraws the table every S seconds (in place on a terminal) and runs
until Ctrl-C or SIGTERM, exit 0. On a locked-down router (`cofuse certs`) give it the monitor
role's file: --config secrets/zenoh/monitor.json5.

examples:
  cofuse status
  cofuse status --connect tcp/10.0.0.5:7447 --site-config configs/site.toml
  cofuse status --watch 2
  cofuse status --config secrets/zenoh/monitor.json5 --site-config configs/site.toml
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import shutil
import sys
import time

import msgspec
import zenoh
from cofuse.services.status.table import ServiceTable, render
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import Health, MessageError, decode
from cofuse.shared.service import (
    Counters,
    Shutdown,
    ZenohSettings,
    add_zenoh_arguments,
    now_ns,
    offer,
    open_session,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import load_site

log = logging.getLogger("cofuse.status")

EXIT_MARKED = 1
POLL_S = 0.05
INBOX_CAPACITY = 10_000
TOKEN_QUERY_TIMEOUT_S = 2.0
MAX_HEALTH_BYTES = 64 * 1024
"""A Health is a few hundred bytes; a larger payload is dropped before it is decoded."""

# Inbox item kinds.
TOKEN, HEALTH = "token", "health"


class StatusConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: str
    watch_s: float | None = None
    """Redraw every this many seconds until stopped; None: print once and exit."""
    wait_s: float = 3.0
    stale_s: float = 6.0
    zeros: bool = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--site-config", metavar="FILE", default="configs/site.toml",
                        help="site file whose services to show (only its `site` name is used; "
                             "default: %(default)s)")
    parser.add_argument("--watch", metavar="SECONDS", type=float, default=None,
                        help="keep watching: redraw the table every SECONDS until Ctrl-C")
    parser.add_argument("--wait", metavar="SECONDS", type=float, default=3.0,
                        help="how long to wait for every service's Health before the (first) "
                             "table, longer than the services' --health-period (default: "
                             "%(default)s)")
    parser.add_argument("--stale", metavar="SECONDS", type=float, default=6.0,
                        help="a service whose newest Health is older than this is marked stale "
                             "(default: %(default)s, three default health periods)")
    parser.add_argument("--zeros", action="store_true",
                        help="also show the counters that are 0")
    parser.add_argument("--log-level", default="warning",
                        choices=["debug", "info", "warning", "error"],
                        help="logging threshold on stderr (default: %(default)s)")
    add_zenoh_arguments(parser)


def build_config(args: argparse.Namespace) -> StatusConfig:
    for name in ("watch", "wait", "stale"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"--{name} must be a positive number of seconds, not {value}")
    settings = zenoh_settings(args)
    if settings.mode == "router":
        raise ConfigError("--mode router: `cofuse status` joins a router as a client or peer")
    return StatusConfig(zenoh=settings, site=load_site(args.site_config).site,
                        watch_s=args.watch, wait_s=args.wait, stale_s=args.stale,
                        zeros=args.zeros)


def run(args: argparse.Namespace) -> int:
    return run_service(args, "status", build_config, main)


def main(config: StatusConfig) -> int:
    shutdown = Shutdown()
    if config.watch_s is None:
        try:  # one attempt: a status that nobody answers is an answer
            session = zenoh.open(config.zenoh.to_config())
        except zenoh.ZError as error:
            log.debug("zenoh.open: %s", error)
            endpoints = config.zenoh.document()["connect"]["endpoints"]
            print(f"cofuse status: no Zenoh router answers at {', '.join(endpoints)}",
                  file=sys.stderr)
            return EXIT_MARKED
    else:
        session = open_session(config.zenoh, shutdown.event)
        if session is None:
            return 0
    with session:
        return _show(config, session, shutdown)


def _show(config: StatusConfig, session: zenoh.Session, shutdown: Shutdown) -> int:
    counters = Counters()
    inbox: queue.Queue = queue.Queue(maxsize=INBOX_CAPACITY)

    def on_token(sample: zenoh.Sample) -> None:
        offer(inbox, (TOKEN, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT),
              counters)

    def on_health(sample: zenoh.Sample) -> None:
        if len(sample.payload) > MAX_HEALTH_BYTES:
            counters.drop("oversized", f"a Health payload over {MAX_HEALTH_BYTES} bytes")
        else:
            offer(inbox, (HEALTH, str(sample.key_expr), sample.payload.to_bytes()), counters)

    alive_key = keys.alive(config.site)
    # Subscribed before the tokens are listed, so no change between the two is missed.
    session.declare_subscriber(keys.health(config.site), on_health)
    session.liveliness().declare_subscriber(alive_key, on_token)
    table = ServiceTable(config.stale_s)
    for reply in session.liveliness().get(alive_key, timeout=TOKEN_QUERY_TIMEOUT_S):
        if reply.ok is not None:
            _take(table, (TOKEN, str(reply.ok.key_expr), True), counters)
    # The first table once every service has reported (or after --wait), not before.
    started = time.monotonic()
    while not shutdown.requested:
        _drain(inbox, table, counters)
        if table.reported() or time.monotonic() - started >= config.wait_s:
            break
        shutdown.event.wait(POLL_S)
    if config.watch_s is None:
        print("\n".join(_lines(config, table, width=None)))
        return 0 if table.healthy(time.monotonic()) else EXIT_MARKED
    tty = sys.stdout.isatty()
    next_draw = time.monotonic()
    while not shutdown.requested:
        _drain(inbox, table, counters)
        if time.monotonic() >= next_draw:
            next_draw += config.watch_s
            width = shutil.get_terminal_size((100, 40)).columns if tty else None
            lines = _lines(config, table, width=width)
            if tty:
                sys.stdout.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
            else:
                sys.stdout.write(time.strftime("%Y-%m-%d %H:%M:%S ") + "\n".join(lines) + "\n\n")
            sys.stdout.flush()
        shutdown.event.wait(POLL_S)
    return 0


def _lines(config: StatusConfig, table: ServiceTable, width: int | None) -> list[str]:
    return render(table, site=config.site, now=time.monotonic(), now_ns=now_ns(),
                  zeros=config.zeros, width=width)


def _drain(inbox: queue.Queue, table: ServiceTable, counters: Counters) -> None:
    while True:
        try:
            item = inbox.get_nowait()
        except queue.Empty:
            return
        _take(table, item, counters)


def _take(table: ServiceTable, item: tuple[str, str, object], counters: Counters) -> None:
    kind, key, value = item
    try:
        parsed = keys.parse(key)
    except keys.KeyExprError as error:
        counters.drop("bad_key", str(error))
        return
    now = time.monotonic()
    if kind == TOKEN:
        table.token(parsed.service, parsed.instance, bool(value), now)
        return
    try:
        health = decode(Health, value)
    except MessageError as error:
        counters.drop("malformed", f"a Health on {key}: {error}")
        return
    table.health(parsed.service, parsed.instance, health, now)
