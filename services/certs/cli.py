"""Write everything a locked-down deployment needs: a CA, the router's TLS certificate, one
user and password per role, and the Zenoh configuration of the router and of every role.

The router then listens on TLS only, logs every client in by user name and password, and lets
each role do only its own work (an access-control list, default deny): a gateway may only
publish readings and calibration samples, an attitude publisher only attitude, calibrate only the
model, the fuser may read readings, attitude and the model and publish estimates, a consumer may
only read estimates and health. Roles and rights: docs/security.md.

Files written into DIR:
  ca.pem, router.pem, router-key.pem   the CA (its key is not kept) and the router's leaf
  credentials.toml                     [roles.NAME] user, password for every role (mode 0600)
  zenoh/router.json5                   `cofuse router --config` (or the eclipse/zenoh router)
  zenoh/users.txt                      the router's user:password dictionary (mode 0600)
  zenoh/ROLE.json5                     `cofuse SERVICE --config` for each role (mode 0600)

examples:
  cofuse certs --out secrets/
  cofuse router --config secrets/zenoh/router.json5
  cofuse fuse --config secrets/zenoh/fuser.json5
  cofuse certs --out secrets --listen 'tls/[::]:7447' --connect tls/zenoh:7447 \\
      --host gateway-pc.local --installed-at /etc/cofuse-secure      (compose, configs/secure/)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cofuse.services.certs.generate import (
    CREDENTIALS_FILE,
    DEFAULT_ENDPOINT,
    CertsConfig,
    generate,
)
from cofuse.services.certs.roles import ANY_SITE, ROLES
from cofuse.shared import keys
from cofuse.shared.config import ConfigError, report_config_error
from cofuse.shared.service import setup_logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", type=Path, required=True,
                        help="folder to write the files into (created; refused if it already "
                             "holds them, unless --force)")
    parser.add_argument("--connect", metavar="ENDPOINT", default=DEFAULT_ENDPOINT,
                        help="the TLS endpoint the clients dial, written into every role's "
                             "config; its host goes into the certificate (default: %(default)s)")
    parser.add_argument("--listen", metavar="ENDPOINT", default=DEFAULT_ENDPOINT,
                        help="the TLS endpoint the router listens on (default: %(default)s; "
                             "tls/[::]:7447 for every interface)")
    parser.add_argument("--host", metavar="NAME", action="append", default=[],
                        help="another DNS name or IP address of the router for its certificate "
                             "(repeatable; localhost and 127.0.0.1 are always in it)")
    parser.add_argument("--site", default=ANY_SITE,
                        help="limit every right to the keys of this site, cofuse/SITE/... "
                             "(default: any site)")
    parser.add_argument("--days", type=int, default=365,
                        help="validity of the certificates in days (default: %(default)s)")
    parser.add_argument("--installed-at", metavar="PATH", type=Path, default=None,
                        help="the path at which the services will see DIR, e.g. where a "
                             "container mounts it; the Zenoh configs name their files under it "
                             "(default: DIR's absolute path)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite the files of an earlier run in DIR (every password and "
                             "certificate changes)")
    parser.add_argument("--log-level", default="warning",
                        choices=["debug", "info", "warning", "error"],
                        help="logging threshold on stderr (default: %(default)s)")


def _tls_host(endpoint: str, option: str) -> str:
    protocol, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if protocol != "tls" or not host or not port.isdigit():
        raise ConfigError(f"{option} {endpoint!r}: give a TLS endpoint, tls/HOST:PORT")
    return host.strip("[]")


def build_config(args: argparse.Namespace) -> CertsConfig:
    connect_host = _tls_host(args.connect, "--connect")
    _tls_host(args.listen, "--listen")
    if args.days < 1:
        raise ConfigError(f"--days must be at least 1, not {args.days}")
    if args.site != ANY_SITE:
        try:
            keys.check_chunk(args.site, "--site")
        except keys.KeyExprError as error:
            raise ConfigError(str(error)) from None
    return CertsConfig(out=args.out, connect=args.connect, listen=args.listen,
                       hosts=(connect_host, *args.host), site=args.site, days=args.days,
                       installed_at=args.installed_at, force=args.force)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    try:
        config = build_config(args)
        files = generate(config)
    except ConfigError as error:
        return report_config_error("cofuse certs", error)
    except OSError as error:
        return report_config_error("cofuse certs", ConfigError(
            f"--out {args.out}: {error.strerror or error}"))
    print(f"wrote the CA, the router's certificate, {CREDENTIALS_FILE} and the Zenoh "
          f"configs into {config.out}:")
    print(f"  cofuse router --config {files.router_config}")
    for role in ROLES:
        print(f"  role {role.name:<9}  --config {files.role_config(role.name)}  ({role.summary})")
    return 0
