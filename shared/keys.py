"""Zenoh key expressions of cofuse (SPEC §4), the only place that formats or parses one.

Every key starts `cofuse/{site}/` so one router can carry several buildings. Builders take the
chunk values; any chunk may be `"*"` (exactly one chunk, any value) to build a subscription, so
`rss(site)` subscribes to the RSS of every formation from every gateway. `parse(key)` turns a
concrete key back into its parts.

| kind                | key expression                                   |
|---------------------|--------------------------------------------------|
| rss                 | cofuse/{site}/rss/{formation}/{gateway}          |
| attitude            | cofuse/{site}/attitude/{formation}/{node}        |
| calibration_samples | cofuse/{site}/calibration/samples/{gateway}      |
| calibration_model   | cofuse/{site}/calibration/model                  |
| estimate            | cofuse/{site}/estimate/{formation}               |
| truth               | cofuse/{site}/truth/{formation}                  |
| alive               | cofuse/{site}/alive/{service}/{instance}         |
| shard               | cofuse/{site}/shard/{service}/{instance}         |
| health              | cofuse/{site}/health/{service}/{instance}        |
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "cofuse"
ANY = "*"

# A chunk is one `/`-separated piece of a key. Zenoh reserves `*` `$` `#` `?` (wildcards, DSL,
# selectors); cofuse also refuses whitespace so names stay easy to type in a shell.
_FORBIDDEN = re.compile(r"[/*$#?\s]")


class KeyExprError(ValueError):
    """A chunk value that cannot be part of a key, or a key that is not a cofuse key."""


def check_chunk(value: str, what: str = "name") -> str:
    """`value` if it can be one chunk of a concrete key, else KeyExprError."""
    if not isinstance(value, str) or not value or _FORBIDDEN.search(value):
        raise KeyExprError(f"{what} {value!r} cannot be part of a key expression: it must be "
                           "non-empty without '/', '*', '$', '#', '?' or whitespace")
    return value


def _chunk(value: str, what: str) -> str:
    return value if value == ANY else check_chunk(value, what)


def _key(*chunks: str) -> str:
    return "/".join((ROOT, *chunks))


def rss(site: str, formation: str = ANY, gateway: str = ANY) -> str:
    return _key(_chunk(site, "site"), "rss", _chunk(formation, "formation"),
                _chunk(gateway, "gateway"))


def attitude(site: str, formation: str = ANY, node: str = ANY) -> str:
    return _key(_chunk(site, "site"), "attitude", _chunk(formation, "formation"),
                _chunk(node, "node"))


def calibration_samples(site: str, gateway: str = ANY) -> str:
    return _key(_chunk(site, "site"), "calibration", "samples", _chunk(gateway, "gateway"))


def calibration_model(site: str) -> str:
    return _key(_chunk(site, "site"), "calibration", "model")


def estimate(site: str, formation: str = ANY) -> str:
    return _key(_chunk(site, "site"), "estimate", _chunk(formation, "formation"))


def truth(site: str, formation: str = ANY) -> str:
    return _key(_chunk(site, "site"), "truth", _chunk(formation, "formation"))


def alive(site: str, service: str = ANY, instance: str = ANY) -> str:
    return _key(_chunk(site, "site"), "alive", _chunk(service, "service"),
                _chunk(instance, "instance"))


def shard(site: str, service: str = ANY, instance: str = ANY) -> str:
    """Liveliness of a service instance that is ready to take a share of the site's work (a
    fuser declares it once it can fuse; `alive` is declared as soon as it joins)."""
    return _key(_chunk(site, "site"), "shard", _chunk(service, "service"),
                _chunk(instance, "instance"))


def health(site: str, service: str = ANY, instance: str = ANY) -> str:
    return _key(_chunk(site, "site"), "health", _chunk(service, "service"),
                _chunk(instance, "instance"))


@dataclass(frozen=True)
class ParsedKey:
    """The parts of a concrete cofuse key; fields that the kind does not have are None."""

    kind: str
    site: str
    formation: str | None = None
    gateway: str | None = None
    node: str | None = None
    service: str | None = None
    instance: str | None = None


# kind -> chunks after `cofuse/{site}/`: literal strings, or `{field}` for a variable chunk.
_LAYOUTS: dict[str, tuple[str, ...]] = {
    "rss": ("rss", "{formation}", "{gateway}"),
    "attitude": ("attitude", "{formation}", "{node}"),
    "calibration_samples": ("calibration", "samples", "{gateway}"),
    "calibration_model": ("calibration", "model"),
    "estimate": ("estimate", "{formation}"),
    "truth": ("truth", "{formation}"),
    "alive": ("alive", "{service}", "{instance}"),
    "shard": ("shard", "{service}", "{instance}"),
    "health": ("health", "{service}", "{instance}"),
}


def formation_of(key: str) -> str:
    """The formation chunk of a concrete `rss` or `attitude` key, with no checks: for a hot path
    that receives on a subscription built by `rss(site)` or `attitude(site)`, whose keys Zenoh
    has already matched to that layout (anything else: `parse`)."""
    return key.split("/", 4)[3]


def parse(key: str) -> ParsedKey:
    """The kind and parts of a concrete cofuse key (as received in `sample.key_expr`)."""
    chunks = str(key).split("/")
    if len(chunks) < 3 or chunks[0] != ROOT:
        raise KeyExprError(f"{key!r} is not a cofuse key (expected {ROOT}/{{site}}/...)")
    site, rest = check_chunk(chunks[1], "site"), chunks[2:]
    for kind, layout in _LAYOUTS.items():
        if len(layout) != len(rest):
            continue
        fields: dict[str, str] = {}
        for pattern, chunk in zip(layout, rest):
            if pattern.startswith("{"):
                fields[pattern[1:-1]] = check_chunk(chunk, pattern[1:-1])
            elif pattern != chunk:
                break
        else:
            return ParsedKey(kind=kind, site=site, **fields)
    raise KeyExprError(f"{key!r} is not one of cofuse's key expressions")
