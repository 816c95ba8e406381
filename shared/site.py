"""The site: one building's radios, where they are and how they are carried. One schema for the
live site file every service reads (configs/site.toml) and for a recording's site.toml
(docs/recording-format.md).

A site has reference nodes (RN) at surveyed positions, mobile nodes (MN), the rigid formations
the MNs are mounted on (host first, each node's offset from the host in the carrier's body
frame) and, for live hardware, its coordinator gateways. Optional everywhere:

- `address` per node: the radio's ZigBee short address. Only services that talk to ZigBee radios
  (`cofuse ingest`, `cofuse sim-coordinator`) need them, and check at load that the nodes they
  use have one (`require_addresses`); a recording of phones or BLE scanners has none.
- `espresense_id` per node: the ESPresense node id (RN) or device id (MN); the node's name when
  not given.
- `height` per node, 2D sites only: when every node has one, link distances are slant ranges.
- `outline`: the floor polygon, where carriers can be.
- `format_version`, `units`, `source`, `licence`: what a recording states about itself.

Decoding is strict: an unknown key, a wrong type, a missing field or an inconsistent value (a
position with the wrong number of coordinates, an address used twice, a node in two formations,
heights on some nodes only...) is an error whose message names the key in msgspec's path
notation, e.g. `$.reference_nodes[2].position`. `load_site` raises it as a ConfigError naming
the file (exit 2 in every command); the recording loader (`shared/recording/site_file.parse_site`) as a
RecordingError with the file's line.

Written by msgspec's TOML encoder (`format_site`, `write_site`): floats are printed in their
shortest round-tripping form, so a site read back is bit-identical.

numpy is imported by the lookups that return arrays, not with the module: the router and ingest
read the site file too, and start in a fraction of a second on a gateway PC without it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import msgspec
import msgspec.toml

from cofuse.shared.config import ConfigError, load_toml

if TYPE_CHECKING:
    import numpy as np

FORMAT_VERSION = 1

# Names become key-expression chunks (shared/keys.py) and CSV cells, so they are restricted to
# characters that are safe there and in a shell.
Name = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=64)]
# ZigBee short addresses: 0x0000 is the coordinator itself, 0xFFF8-0xFFFF are broadcast/reserved.
Address = Annotated[int, msgspec.Meta(ge=0x0001, le=0xFFF7)]
# ESPresense ids are one MQTT topic level (espresense/devices/{device_id}/{node_id}): no `/`, no
# wildcards, no whitespace. Device ids such as `iBeacon:e5b9...-0-0` contain colons.
EspresenseId = Annotated[str, msgspec.Meta(pattern=r"^[^/+#\s]+$", max_length=128)]
Vertex = Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]


class _Strict(msgspec.Struct, forbid_unknown_fields=True, frozen=True, omit_defaults=True):
    # omit_defaults: TOML has no null, so optional fields left unset are not written at all.
    pass


class Units(_Strict):
    """Units of a recording's tables. Only the SI-style units cofuse uses on the wire are
    accepted, except that hand-written attitude may be in degrees."""

    length: Literal["m"] = "m"
    angle: Literal["rad", "deg"] = "rad"
    rss: Literal["dBm"] = "dBm"
    time: Literal["ns"] = "ns"


class ReferenceNode(_Strict):
    """A fixed node at a surveyed position (metres, site frame). In a 2D site, `height` (metres)
    is its height above the floor."""

    name: Name
    position: list[float]
    height: float | None = None
    address: Address | None = None
    espresense_id: EspresenseId | None = None
    """The ESPresense node id of this scanner; None: the node's name."""


class MobileNode(_Strict):
    """A node on a carrier; its position comes from the filter. `height` as for reference nodes
    (2D sites only): a tag at a fixed height, such as a robot's mast or a lanyard."""

    name: Name
    height: float | None = None
    address: Address | None = None
    espresense_id: EspresenseId | None = None
    """The ESPresense device id of this tag; None: the node's name."""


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
    port: Annotated[str, msgspec.Meta(min_length=1)] | None = None


class Site(_Strict, dict=True, kw_only=True):
    """One building. `dim` (2 or 3) is the number of coordinates of every position and offset.

    `outline`: the floor's outline as polygon vertices [x, y] (metres, site frame; closed
    implicitly): where carriers can be. Trackers and baselines keep their fixes inside it.
    """

    # Field order is the order of the written file: scalars first, then the tables.
    format_version: int = FORMAT_VERSION
    site: Name
    dim: Literal[2, 3]
    source: str | None = None
    licence: str | None = None
    outline: Annotated[list[Vertex], msgspec.Meta(min_length=3)] | None = None
    units: Units = Units()
    reference_nodes: Annotated[list[ReferenceNode], msgspec.Meta(min_length=1)]
    mobile_nodes: Annotated[list[MobileNode], msgspec.Meta(min_length=1)]
    formations: Annotated[list[Formation], msgspec.Meta(min_length=1)]
    gateways: list[Gateway] = []

    def __post_init__(self) -> None:
        # Raised messages name the offending key in msgspec's path notation.
        if self.format_version != FORMAT_VERSION:
            raise ValueError(f"`$.format_version` is {self.format_version}; this cofuse reads "
                             f"version {FORMAT_VERSION}")
        rns, mns = self.reference_nodes, self.mobile_nodes
        for i, rn in enumerate(rns):
            _check_point(f"$.reference_nodes[{i}].position", rn.position, self.dim)
        for i, vertex in enumerate(self.outline or ()):
            _check_point(f"$.outline[{i}]", vertex, 2)
        _unique("name", [("reference_nodes", i, n.name) for i, n in enumerate(rns)]
                + [("mobile_nodes", i, n.name) for i, n in enumerate(mns)])
        _unique("address", [("reference_nodes", i, n.address) for i, n in enumerate(rns)
                            if n.address is not None]
                + [("mobile_nodes", i, n.address) for i, n in enumerate(mns)
                   if n.address is not None], show=lambda a: f"0x{a:04X}")
        # An ESPresense node id names a scanner and a device id a tag: each unique in its table.
        for table, nodes in (("reference_nodes", rns), ("mobile_nodes", mns)):
            _unique_ids(table, nodes)
        _unique("name", [("formations", i, f.name) for i, f in enumerate(self.formations)])
        _unique("name", [("gateways", i, g.name) for i, g in enumerate(self.gateways)])
        self._check_heights()
        _check_formations(self.formations, mns, self.dim)
        nodes = {n.name for n in (*rns, *mns)}
        for i, formation in enumerate(self.formations):
            if formation.name in nodes:
                raise ValueError(f"`$.formations[{i}].name` {formation.name!r} is also a node "
                                 "name; truth.csv and the keys could not tell them apart")

    def _check_heights(self) -> None:
        heights = [("reference_nodes", i, n.height) for i, n in enumerate(self.reference_nodes)]
        heights += [("mobile_nodes", i, n.height) for i, n in enumerate(self.mobile_nodes)]
        given = [h is not None for _, _, h in heights]
        if not any(given):
            return
        if self.dim == 3:
            table, i, _ = heights[given.index(True)]
            raise ValueError(f"`$.{table}[{i}].height` is only for 2D sites; in a 3D site the "
                             "height is the position's z")
        if not all(given):
            table, i, _ = heights[given.index(False)]
            raise ValueError(f"`$.{table}[{i}].height` is missing: give a height to every node "
                             "of a 2D site or to none")
        for table, i, h in heights:
            if not math.isfinite(h):
                raise ValueError(f"`$.{table}[{i}].height` is {h}, not a finite number")

    # Lookups, built once per Site.

    @cached_property
    def rn_names(self) -> tuple[str, ...]:
        return tuple(rn.name for rn in self.reference_nodes)

    @cached_property
    def mn_names(self) -> tuple[str, ...]:
        return tuple(mn.name for mn in self.mobile_nodes)

    @cached_property
    def node_names(self) -> tuple[str, ...]:
        """Every node: RNs first, then MNs; the index space of RssTable.receiver/transmitter."""
        return self.rn_names + self.mn_names

    @cached_property
    def node_index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.node_names)}

    @cached_property
    def rn_by_name(self) -> dict[str, ReferenceNode]:
        return {rn.name: rn for rn in self.reference_nodes}

    @cached_property
    def rn_by_address(self) -> dict[int, ReferenceNode]:
        """RNs that have a radio address, by address."""
        return {rn.address: rn for rn in self.reference_nodes if rn.address is not None}

    @cached_property
    def mn_by_address(self) -> dict[int, MobileNode]:
        """MNs that have a radio address, by address."""
        return {mn.address: mn for mn in self.mobile_nodes if mn.address is not None}

    @cached_property
    def rn_positions(self) -> np.ndarray:
        """(N, dim) surveyed positions."""
        return _array([rn.position for rn in self.reference_nodes])

    @property
    def has_heights(self) -> bool:
        """True for a 2D site whose nodes have heights (distances are then slant ranges)."""
        return self.reference_nodes[0].height is not None

    @cached_property
    def rn_heights(self) -> np.ndarray | None:
        """(N,) RN heights, or None."""
        if not self.has_heights:
            return None
        return _array([rn.height for rn in self.reference_nodes])

    @cached_property
    def mn_heights(self) -> dict[str, float] | None:
        """MN name -> height, or None."""
        if not self.has_heights:
            return None
        return {mn.name: float(mn.height) for mn in self.mobile_nodes}

    @cached_property
    def outline_vertices(self) -> np.ndarray | None:
        """(V, 2) floor outline, or None."""
        return None if self.outline is None else _array(self.outline)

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

    def body_offsets(self, formation: str) -> np.ndarray:
        """(M, dim) body-frame offsets of a formation's nodes, host first."""
        return _array(self.formation_by_name[formation].body_offsets)

    def node_heights(self, formation: str) -> np.ndarray | None:
        """(M,) heights of a formation's nodes (2D sites with heights), else None."""
        heights = self.mn_heights
        if heights is None:
            return None
        return _array([heights[n] for n in self.formation_by_name[formation].nodes])

    def height_delta(self, formation: str) -> np.ndarray | None:
        """(M, N) each node's height minus each RN's (2D sites with heights), else None: the
        vertical leg of the slant range of every link of the formation."""
        nodes = self.node_heights(formation)
        return None if nodes is None else nodes[:, None] - self.rn_heights[None, :]

    def rn_distance(self, a: int, b: int) -> float:
        """Surveyed distance between RN indices `a` and `b` (slant range in a site with
        heights): the length of an RN-to-RN calibration link."""
        distance = math.dist(self.reference_nodes[a].position, self.reference_nodes[b].position)
        if self.has_heights:
            distance = math.hypot(distance, self.rn_heights[a] - self.rn_heights[b])
        return distance

    def peer_distance(self, formation: str, i: int, k: int) -> float:
        """Rigid distance between nodes i and k of a formation (their body offsets; slant range
        in a site with heights): the length of a link between buddies."""
        nodes = self.formation_by_name[formation]
        distance = math.dist(nodes.body_offsets[i], nodes.body_offsets[k])
        if self.has_heights:
            distance = math.hypot(distance, self.mn_heights[nodes.nodes[i]]
                                  - self.mn_heights[nodes.nodes[k]])
        return distance

    def link_distance(self, rn: int, mn_position: np.ndarray, mn_name: str) -> np.ndarray:
        """Distance from RN index `rn` to an MN at `mn_position` (..., dim): Euclidean, with the
        height difference added in quadrature in a 2D site with heights."""
        import numpy as np  # see the module's docstring

        delta = np.asarray(mn_position, dtype=float) - self.rn_positions[rn]
        squared = np.sum(delta ** 2, axis=-1)
        if self.has_heights:
            squared = squared + (self.mn_heights[mn_name] - self.rn_heights[rn]) ** 2
        return np.sqrt(squared)


def _array(values: object) -> np.ndarray:
    import numpy as np  # see the module's docstring

    return np.array(values, dtype=float)


def _check_point(where: str, point: list[float], dim: int) -> None:
    if len(point) != dim:
        raise ValueError(f"`{where}` has {len(point)} coordinates but `dim` is {dim}")
    for c, value in enumerate(point):
        if not math.isfinite(value):
            raise ValueError(f"`{where}[{c}]` is {value}, not a finite number")


def _check_formations(formations: Sequence[Formation], mobile_nodes: Sequence[MobileNode],
                      dim: int) -> None:
    """Every node is a known mobile node in exactly one formation, one body offset per node,
    the host's all zeros."""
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
            _check_point(f"{where}.body_offsets[{k}]", offset, dim)
        if any(c != 0.0 for c in formation.body_offsets[0]):
            raise ValueError(f"`{where}.body_offsets[0]` is the host's offset from itself "
                             "and must be all zeros")
    for i, mn in enumerate(mobile_nodes):
        if mn.name not in member_of:
            raise ValueError(f"`$.mobile_nodes[{i}]` ({mn.name!r}) belongs to no formation")


def _unique(field: str, entries: Iterable[tuple[str, int, object]], show=repr) -> None:
    seen: dict[object, str] = {}
    for table, index, value in entries:
        where = f"$.{table}[{index}].{field}"
        if value in seen:
            raise ValueError(f"`{where}` {show(value)} is already used by `{seen[value]}`")
        seen[value] = where


def _unique_ids(table: str, nodes: Sequence[ReferenceNode | MobileNode]) -> None:
    """ESPresense ids of one table, a node without one standing for its name."""
    seen: dict[str, str] = {}
    for i, node in enumerate(nodes):
        field = "name" if node.espresense_id is None else "espresense_id"
        ident = node.espresense_id or node.name
        where = f"$.{table}[{i}].{field}"
        if ident in seen:
            raise ValueError(f"`{where}` {ident!r} is already the ESPresense id of "
                             f"`{seen[ident]}`")
        seen[ident] = where


def load_site(path: str | Path) -> Site:
    """The site file at `path`, checked; ConfigError names the file and the key."""
    return load_toml(path, Site)


def require_addresses(site: Site, path: str | Path, nodes: Iterable[str], needed_by: str) -> None:
    """ConfigError naming the key unless each of `nodes` (names of RNs or MNs) has a radio
    address: for the services that turn ZigBee frames into readings or back."""
    tables = {rn.name: ("reference_nodes", i, rn) for i, rn in enumerate(site.reference_nodes)}
    tables |= {mn.name: ("mobile_nodes", i, mn) for i, mn in enumerate(site.mobile_nodes)}
    for name in nodes:
        table, i, node = tables[name]
        if node.address is None:
            raise ConfigError(f"{path}: `$.{table}[{i}].address` is missing: {needed_by} needs "
                              f"the radio address of {name!r}")


def format_site(site: Site, comment: str | None = None) -> str:
    """The TOML text of `site` (msgspec's encoder; floats exact), after `comment` as `#` lines.
    Comments of a file that was read are not kept."""
    header = "".join(f"# {line}".rstrip() + "\n" for line in comment.splitlines()) + "\n" \
        if comment else ""
    return header + msgspec.toml.encode(site).decode("utf-8")


def write_site(site: Site, path: str | Path, comment: str | None = None) -> None:
    """Write `site` to the file `path` (folders created as needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_site(site, comment), encoding="utf-8")
