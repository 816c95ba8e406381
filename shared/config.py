"""Strict configuration files: the site file, and the loader every service's settings use.

A site file (TOML) describes one building: its reference nodes (RN) with their ZigBee short
addresses and surveyed positions, its mobile nodes (MN), how the MNs are grouped into rigid
formations (host first, each node's offset from the host in the carrier's body frame), and its
coordinator gateways. See configs/site.toml for a commented example.

Decoding is strict: an unknown key, a wrong type, a missing field or an inconsistent value
(a position with the wrong number of coordinates, an address used twice, a node in two
formations, a formation naming a node that does not exist...) raises ConfigError whose message
names the file and the key, e.g.

    configs/site.toml: Object missing required field `position` - at `$.reference_nodes[2]`

Every cofuse command given a bad configuration prints that message and exits with EXIT_CONFIG (2).
"""

from __future__ import annotations

import math
import sys
import tomllib
from collections.abc import Iterable, Sequence
from functools import cached_property
from pathlib import Path
from typing import Annotated, Literal, TypeVar

import msgspec

EXIT_CONFIG = 2

# Names become key-expression chunks (shared/keys.py), so they are restricted to characters that
# are safe there and in a shell.
Name = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=64)]
# ZigBee short addresses: 0x0000 is the coordinator itself, 0xFFF8-0xFFFF are broadcast/reserved.
Address = Annotated[int, msgspec.Meta(ge=0x0001, le=0xFFF7)]
# An ESPresense node or device id is one level of an MQTT topic (`espresense/devices/{device}/
# {node}`), so it cannot hold the topic separator or wildcards; ids such as "irk:0123abcd..." or
# "iBeacon:uuid-1-2" are common, so ':' and the like are allowed.
EspresenseId = Annotated[str, msgspec.Meta(pattern=r"^[^/+#\s]+$", max_length=128)]


class ConfigError(Exception):
    """A configuration file that cannot be used; the message names the file and the key."""


def report_config_error(prog: str, error: ConfigError) -> int:
    """The CLI convention for a bad configuration: one line on stderr, exit code 2."""
    print(f"{prog}: configuration error: {error}", file=sys.stderr)
    return EXIT_CONFIG


class _Strict(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    pass


class ReferenceNode(_Strict):
    """A fixed node at a surveyed position (metres, site frame). `espresense_id` is the id of the
    ESPresense node at this position (its room name as ESPresense slugifies it, the last level
    of `espresense/devices/{device}/{node}`); None means the node's `name`."""

    name: Name
    address: Address
    position: list[float]
    espresense_id: EspresenseId | None = None


class MobileNode(_Strict):
    """A node on a carrier; its position comes from the filter. `espresense_id` is the id under
    which ESPresense reports this radio (e.g. "irk:...", "iBeacon:...", or an alias set in
    ESPresense); None means the node's `name`."""

    name: Name
    address: Address
    espresense_id: EspresenseId | None = None


class Formation(_Strict):
    """Mobile nodes rigidly mounted on one carrier. `nodes[0]` is the host; `body_offsets[i]` is
    node i's offset from the host in the carrier's body frame (x forward, y left, z up), so
    `body_offsets[0]` is all zeros."""

    name: Name
    nodes: Annotated[list[Name], msgspec.Meta(min_length=1)]
    body_offsets: list[list[float]]

    @property
    def host(self) -> str:
        return self.nodes[0]


class Gateway(_Strict):
    """A coordinator on a serial line. `port` is a pyserial URL (a device path such as
    /dev/serial/by-id/..., socket://host:port, loop://); `cofuse ingest --port` overrides it."""

    name: Name
    port: str | None = None


class SiteConfig(_Strict, dict=True):
    """One building. `dim` (2 or 3) is the number of coordinates of every position and offset."""

    site: Name
    dim: Literal[2, 3]
    reference_nodes: Annotated[list[ReferenceNode], msgspec.Meta(min_length=1)]
    mobile_nodes: list[MobileNode]
    formations: list[Formation]
    gateways: list[Gateway] = []

    def __post_init__(self) -> None:
        # Raised messages name the offending key in msgspec's path notation.
        for i, rn in enumerate(self.reference_nodes):
            check_point(f"$.reference_nodes[{i}].position", rn.position, self.dim)
        _unique("name", [("reference_nodes", i, rn.name) for i, rn in enumerate(self.reference_nodes)]
                + [("mobile_nodes", i, mn.name) for i, mn in enumerate(self.mobile_nodes)])
        _unique("address", [("reference_nodes", i, rn.address)
                            for i, rn in enumerate(self.reference_nodes)]
                + [("mobile_nodes", i, mn.address) for i, mn in enumerate(self.mobile_nodes)],
                show=lambda a: f"0x{a:04X}")
        _unique_espresense_ids("reference_nodes", self.reference_nodes)
        _unique_espresense_ids("mobile_nodes", self.mobile_nodes)
        _unique("name", [("formations", i, f.name) for i, f in enumerate(self.formations)])
        _unique("name", [("gateways", i, g.name) for i, g in enumerate(self.gateways)])

        check_formations(self.formations, self.mobile_nodes, self.dim)

    # Lookups for the services (built once per SiteConfig).

    @cached_property
    def rn_by_address(self) -> dict[int, ReferenceNode]:
        return {rn.address: rn for rn in self.reference_nodes}

    @cached_property
    def mn_by_address(self) -> dict[int, MobileNode]:
        return {mn.address: mn for mn in self.mobile_nodes}

    @cached_property
    def rn_by_name(self) -> dict[str, ReferenceNode]:
        return {rn.name: rn for rn in self.reference_nodes}

    @cached_property
    def formation_by_name(self) -> dict[str, Formation]:
        return {f.name: f for f in self.formations}

    @cached_property
    def formation_of_node(self) -> dict[str, Formation]:
        """MN name -> the formation it is mounted on."""
        return {node: f for f in self.formations for node in f.nodes}

    def gateway(self, name: str) -> Gateway:
        for gateway in self.gateways:
            if gateway.name == name:
                return gateway
        known = ", ".join(g.name for g in self.gateways) or "none"
        raise KeyError(f"gateway {name!r} is not in the site file (known: {known})")


def check_point(where: str, point: list[float], dim: int) -> None:
    if len(point) != dim:
        raise ValueError(f"`{where}` has {len(point)} coordinates but `dim` is {dim}")
    for c, value in enumerate(point):
        if not math.isfinite(value):
            raise ValueError(f"`{where}[{c}]` is {value}, not a finite number")


def check_formations(formations: Sequence, mobile_nodes: Sequence, dim: int) -> None:
    """The formation rules that a live site file and a recording's site share: every node is a
    known mobile node in exactly one formation, one body offset per node, the host's all zeros.
    Errors name the key (`$.formations[i]...`); `formations` and `mobile_nodes` need only `name`,
    `nodes` and `body_offsets`."""
    mobile = {mn.name for mn in mobile_nodes}
    member_of: dict[str, str] = {}
    for i, formation in enumerate(formations):
        where = f"$.formations[{i}]"
        for k, node in enumerate(formation.nodes):
            if node not in mobile:
                raise ValueError(f"`{where}.nodes[{k}]` names {node!r}, which is not one of "
                                 "`mobile_nodes`")
            if node in member_of:
                raise ValueError(f"`{where}.nodes[{k}]`: {node!r} is already in formation "
                                 f"{member_of[node]!r}; a node belongs to one formation")
            member_of[node] = formation.name
        if len(formation.body_offsets) != len(formation.nodes):
            raise ValueError(f"`{where}.body_offsets` has {len(formation.body_offsets)} "
                             f"offsets for {len(formation.nodes)} nodes")
        for k, offset in enumerate(formation.body_offsets):
            check_point(f"{where}.body_offsets[{k}]", offset, dim)
        if any(c != 0.0 for c in formation.body_offsets[0]):
            raise ValueError(f"`{where}.body_offsets[0]` is the host's offset from itself "
                             "and must be all zeros")
    for i, mn in enumerate(mobile_nodes):
        if mn.name not in member_of:
            raise ValueError(f"`$.mobile_nodes[{i}]` ({mn.name!r}) belongs to no formation")


def _unique_espresense_ids(table: str, nodes: Sequence[ReferenceNode | MobileNode]) -> None:
    """One ESPresense id per node (its `espresense_id`, else its name) within `table`: ESPresense
    node ids (RNs) and device ids (MNs) are separate topic levels, so they may repeat across."""
    seen: dict[str, str] = {}
    for i, node in enumerate(nodes):
        ident = node.espresense_id or node.name
        where = f"$.{table}[{i}].{'name' if node.espresense_id is None else 'espresense_id'}"
        if ident in seen:
            raise ValueError(f"`{where}` {ident!r} is already the ESPresense id of `{seen[ident]}`")
        seen[ident] = where


def _unique(field: str, entries: Iterable[tuple[str, int, object]], show=repr) -> None:
    seen: dict[object, str] = {}
    for table, index, value in entries:
        where = f"$.{table}[{index}].{field}"
        if value in seen:
            raise ValueError(f"`{where}` {show(value)} is already used by `{seen[value]}`")
        seen[value] = where


T = TypeVar("T")


def load_toml(path: str | Path, config_type: type[T]) -> T:
    """Decode the TOML file `path` strictly into `config_type`; ConfigError names file and key."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        raw = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return msgspec.convert(raw, config_type)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def load_site_config(path: str | Path) -> SiteConfig:
    """The site file at `path`, checked; ConfigError names the file and the key."""
    return load_toml(path, SiteConfig)
