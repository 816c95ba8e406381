"""How a cofuse process joins the Zenoh network: its command-line options, cofuse's safe defaults,
and a user's `--config ZENOH.json5` merged over those defaults, never in place of them.

The defaults keep a process to itself: client mode (a service) connecting to DEFAULT_ROUTER, or a
router listening on DEFAULT_ROUTER; every listen endpoint on loopback; multicast scouting off;
quick reconnects. A `--config` file (JSON5, the documented route to TLS and access control) is
merged key by key over them, and `--mode`, `--connect`, `--listen` over the file, so an empty file
changes nothing. What opens a process to the network — peer mode, a listen endpoint that is not
loopback, multicast scouting — happens only when the file or an option says so, and is logged once
as a warning.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
from pathlib import Path
from typing import Literal

import json5
import msgspec
import zenoh

from cofuse.shared.config import PARSE_ERRORS, ConfigError

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
# A peer's default listen endpoint: loopback, any free port (Zenoh's own default is tcp/[::]:0).
LOOPBACK_PEER = "tcp/127.0.0.1:0"
# One attempt to reach the router; failed attempts are repeated until the service is stopped, so
# a service started before the router waits instead of dying, yet still reacts to SIGTERM.
CONNECT_ATTEMPT_MS = 500
# Reconnect quickly after a router restart (NOTES: data flows again after about 0.3 s instead of
# about 4 s with Zenoh's default backoff).
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
MAX_MESSAGE_BYTES = 1 << 20
"""The largest message a cofuse process's Zenoh transport reassembles (its
`transport/link/rx/max_message_size`; Zenoh's own default is 1 GiB): a larger one is dropped by
Zenoh while it arrives, before any buffer of that size exists, so a flood of huge payloads cannot
grow a process's memory. cofuse's largest messages are a few tens of KiB (a round of 1 000 RNs is
about 20 KiB); the services' own payload limits (64 KiB and below, counted as `oversized`) sit
under it. Zenoh does not report these drops to cofuse: they appear in no counter."""
TX_QUEUE_BATCHES = 16
TX_BATCH_BYTES = 16 * 1024
"""How many batches a link's data queue holds before Zenoh drops a put
(`transport/link/tx/queue/size/data`; Zenoh's own default is 2, its maximum 16), and how large a
batch is (`transport/link/tx/batch_size`, Zenoh's default 65 535 bytes). Zenoh batches for about
1 ms, so 2 batches are a couple of milliseconds of traffic: a sender whose transmit thread is not
scheduled for longer — any process on a loaded 2-core gateway — dropped readings and estimates
that nothing counted (`cofuse bench pipeline` at 500 formations: 0.1–0.2 % of the rounds lost on
the way; with 16 batches, none in seven runs). 16 batches of 64 KiB, though, cost the fuser
about a tenth more CPU and its processing latency with it (K = 300: 0.67–0.76 core against
0.62–0.67), which 16 batches of 16 KiB do not (0.64–0.65), in a quarter of the memory the queue
cycles through. Either way the queue holds some 16 ms of traffic: a batch leaves after about
1 ms, long before cofuse's messages (under 1 KiB but for a rare large round, which Zenoh
fragments) fill 16 KiB. A slow receiver still meets Zenoh's drop policy, only later."""
MODES = ("client", "peer", "router")
# Link protocols that never leave the machine; every other one must name a loopback host.
LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial"})

Mode = Literal["client", "peer", "router"]

_warned: set[str] = set()
"""Widening warnings already logged by this process (a process builds its config more than once)."""


def safe_defaults(mode: Mode) -> dict:
    """cofuse's Zenoh configuration for `mode`, under any file and option."""
    listen = {"router": [DEFAULT_ROUTER], "peer": [LOOPBACK_PEER], "client": []}[mode]
    return {
        "mode": mode,
        "connect": {"endpoints": [DEFAULT_ROUTER] if mode == "client" else [],
                    "timeout_ms": CONNECT_ATTEMPT_MS, "retry": dict(CONNECT_RETRY)},
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"rx": {"max_message_size": MAX_MESSAGE_BYTES},
                               "tx": {"queue": {"size": {"data": TX_QUEUE_BATCHES}},
                                      "batch_size": TX_BATCH_BYTES}}},
    }


def merged(base: dict, override: dict) -> dict:
    """`override` over `base`, table by table: a key of `override` replaces the same key of
    `base`, except that two tables are merged the same way."""
    result = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(result.get(key), dict):
            result[key] = merged(result[key], value)
        else:
            result[key] = value
    return result


def read_config_file(path: str) -> dict:
    """The JSON5 object in `path`; ConfigError naming the file if it is unreadable or not one."""
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise ConfigError(f"{path}: {error.strerror or error}") from None
    try:
        document = json5.loads(data.decode("utf-8"))
    except PARSE_ERRORS as error:
        raise ConfigError(f"{path}: not a JSON5 file: {error}") from None
    if not isinstance(document, dict):
        raise ConfigError(f"{path}: a Zenoh configuration is a JSON5 object {{...}}, not "
                          f"{type(document).__name__}")
    return document


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (`proto/address[?metadata][#config]`) stays on this machine."""
    protocol, _, address = endpoint.partition("/")
    if protocol in LOCAL_PROTOCOLS:
        return True
    host = address.split("?", 1)[0].split("#", 1)[0].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may be anything
        return False


def _for_mode(value: object, mode: str) -> object:
    """A value of the Zenoh configuration that may be given per mode ({router: ..., peer: ...})."""
    return value.get(mode) if isinstance(value, dict) else value


class ZenohSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How a process joins the Zenoh network: `mode`, `connect`, `listen` from the command line
    (empty: not given), `config_file` the user's Zenoh JSON5 file. `to_config` merges them over
    cofuse's safe defaults: defaults < file < options."""

    mode: Mode | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None

    def document(self) -> dict:
        """The merged configuration as a JSON-able dict; ConfigError for a bad file."""
        user = {} if self.config_file is None else read_config_file(self.config_file)
        mode = self.mode or user.get("mode") or "client"
        if mode not in MODES:
            raise ConfigError(f"{self.config_file}: `mode` must be one of {', '.join(MODES)}, "
                              f"not {mode!r}")
        document = merged(safe_defaults(mode), user)
        document["mode"] = mode
        for section, endpoints in (("connect", self.connect), ("listen", self.listen)):
            if not endpoints:
                continue
            if not isinstance(document[section], dict):
                raise ConfigError(f"{self.config_file}: `{section}` must be an object")
            document[section] = {**document[section], "endpoints": list(endpoints)}
        return document

    def to_config(self, *, warn: bool = True) -> zenoh.Config:
        """The Zenoh configuration; with `warn`, what widens the defaults is logged (once per
        process). ConfigError for a file or option that Zenoh refuses."""
        try:
            config = zenoh.Config.from_json5(json.dumps(self.document()))
        except zenoh.ZError as error:
            source = self.config_file or "--connect/--listen"
            raise ConfigError(f"{source}: not a valid Zenoh configuration: {error}") from None
        widened = widenings(config)
        if warn and widened:
            source = f"--config {self.config_file}" if self.config_file else "the options"
            message = (f"the Zenoh configuration ({source}) widens cofuse's safe defaults: "
                       f"{'; '.join(widened)}")
            if message not in _warned:
                _warned.add(message)
                log.warning("%s", message)
        return config

    def check(self) -> None:
        """ConfigError now, at start-up, if the --config file cannot be used."""
        if self.config_file is not None:
            ZenohSettings(mode=self.mode, config_file=self.config_file).to_config(warn=False)


def widenings(config: zenoh.Config) -> list[str]:
    """What in `config` opens the process beyond loopback (empty for cofuse's defaults)."""
    mode = json.loads(config.get_json("mode"))
    found = ["peer mode (other peers may connect to it directly)"] if mode == "peer" else []
    endpoints = _for_mode(json.loads(config.get_json("listen/endpoints")), mode) or []
    found += [f"listens on {endpoint} (not loopback)" for endpoint in endpoints
              if not is_loopback(endpoint)]
    if _for_mode(json.loads(config.get_json("scouting/multicast/enabled")), mode) is not False:
        found.append("multicast scouting on (announces itself on the LAN)")
    return found


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_mode: Mode | None = None) -> None:
    """`--connect`, `--listen`, `--mode`, `--config`: how this process joins the Zenoh network.
    `default_mode` None means client unless the --config file says otherwise."""
    group = parser.add_argument_group("Zenoh network")
    group.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                       help=f"Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                            f"a client with none connects to {DEFAULT_ROUTER})")
    group.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                       help="Zenoh endpoint to listen on (repeatable; a router with none listens "
                            f"on {DEFAULT_ROUTER}, a peer on {LOOPBACK_PEER})")
    group.add_argument("--mode", choices=list(MODES), default=default_mode,
                       help=f"Zenoh session mode (default: {default_mode or 'client, or the mode of --config'})")
    group.add_argument("--config", metavar="FILE", default=None,
                       help="Zenoh JSON5 configuration (TLS, user/password, ...) merged over "
                            "cofuse's defaults (client, loopback only, no multicast scouting); "
                            "the options above override it; anything that widens the defaults "
                            "is logged as a warning")


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    """The settings of the parsed options; ConfigError if the --config file cannot be used."""
    settings = ZenohSettings(mode=args.mode, connect=tuple(args.connect),
                             listen=tuple(args.listen), config_file=args.config)
    settings.check()
    return settings
