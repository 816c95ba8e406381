"""Embedded Zenoh router: the meeting point of every cofuse service, in a Python process.

Listens on tcp/127.0.0.1:7447 unless --listen or a --config file says otherwise, with multicast
scouting off (so it never announces itself beyond the endpoints given); a --config file is merged
over these defaults, and anything that widens them is logged. `cofuse certs` writes the config of
a locked-down router: TLS only, a login per role, access control by role (docs/security.md). It
keeps the newest estimate of every formation and answers queries for them
(services/router/cache.py), so that a fuser taking a formation over continues its track. For a
deployment, the official `eclipse/zenoh` router image does the same job; this one needs
nothing beyond the Python package. It declares its liveliness token cofuse/{site}/alive/router/{instance} and publishes
Health (open transports, i.e. connected sessions) for the site of --site-config.

examples:
  cofuse router --listen tcp/127.0.0.1:7447 --site-config configs/site.toml
  cofuse router --config secrets/zenoh/router.json5
"""

from __future__ import annotations

import argparse
import logging
import time

import msgspec
import zenoh
from cofuse.services.router.cache import EstimateCache
from cofuse.shared.config import ConfigError
from cofuse.shared.service import (
    Counters,
    ServiceRuntime,
    ZenohSettings,
    add_service_arguments,
    run_service,
    zenoh_settings,
)
from cofuse.shared.site import load_site

log = logging.getLogger("cofuse.router")

SERVICE = "router"
QUERY_POLL_S = 0.005
"""How long a query for the cached estimates waits at most before the loop answers it."""


class RouterConfig(msgspec.Struct, frozen=True):
    zenoh: ZenohSettings
    site: str
    instance: str = "main"
    health_period: float = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser, default_mode="router", instance="router")


def build_config(args: argparse.Namespace) -> RouterConfig:
    site = load_site(args.site_config)
    settings = zenoh_settings(args)
    if settings.mode != "router":
        raise ConfigError(f"--mode {settings.mode}: `cofuse router` only runs in router mode")
    return RouterConfig(zenoh=settings, site=site.site, instance=args.instance,
                        health_period=args.health_period)


def run(args: argparse.Namespace) -> int:
    return run_service(args, SERVICE, build_config, main)


def main(config: RouterConfig) -> int:
    counters = Counters()
    try:
        runtime = ServiceRuntime(config.zenoh, config.site, SERVICE, config.instance, counters,
                                 health_period=config.health_period)
        with runtime:
            if runtime.session is None:
                return 0
            log.info("routing on %s", config.zenoh.to_config().get_json("listen/endpoints"))
            cache = EstimateCache(runtime.session, counters)
            next_count = 0.0
            while not runtime.wait(QUERY_POLL_S):
                cache.serve()
                if time.monotonic() >= next_count:
                    next_count = time.monotonic() + 0.2
                    counters.set("transports_open", len(runtime.session.info.transports()))
                runtime.tick()
    except zenoh.ZError as error:
        log.error("cannot start the router: %s", error)
        return 1
    return 0

