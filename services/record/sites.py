"""The two site descriptions a recording moves between: the live site file every service reads
(shared/config.SiteConfig: radio addresses required, gateways) and a recording's site.toml
(shared/recording.Site: addresses optional, heights and units allowed).

`cofuse record` writes the live site as the recording's site; `cofuse replay` checks that the
live site it publishes into describes the recording's nodes, or writes a live site file for a
recording that came from elsewhere (`cofuse import`, a hand-written one).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

from cofuse.shared import recording
from cofuse.shared.config import ConfigError, SiteConfig
from cofuse.shared.recording import Site

# Node positions written by `cofuse record` are exact (repr floats); a hand-made live site file
# that agrees with the recording to a micrometre is the same survey.
POSITION_TOLERANCE_M = 1e-6
FIRST_ADDRESS = 0x0001
LAST_ADDRESS = 0xFFF7


def recording_site(live: SiteConfig, source: str) -> Site:
    """The recording site.toml of the live site `live` (every node, formation and address)."""
    try:
        return Site(
            site=live.site, dim=live.dim, source=source,
            reference_nodes=[recording.ReferenceNode(name=rn.name, position=list(rn.position),
                                                     address=rn.address)
                             for rn in live.reference_nodes],
            mobile_nodes=[recording.MobileNode(name=mn.name, address=mn.address)
                          for mn in live.mobile_nodes],
            formations=[recording.Formation(name=f.name, nodes=list(f.nodes),
                                            body_offsets=[list(o) for o in f.body_offsets])
                        for f in live.formations])
    except ValueError as exc:  # e.g. a site without mobile nodes: nothing could be recorded
        raise ConfigError(f"site {live.site!r} cannot be recorded: {exc}") from None


def check_compatible(site: Site, live: SiteConfig, live_path: Path | str) -> None:
    """ConfigError (naming the live file and key) unless `live` has the recording's reference
    nodes at the same positions and its formations with the same nodes and body offsets — what
    a fuser needs to make of the replayed readings what the recording's own site says."""
    if live.dim != site.dim:
        raise ConfigError(f"{live_path}: `$.dim` is {live.dim} but the recording is {site.dim}-D")
    for rn in site.reference_nodes:
        other = live.rn_by_name.get(rn.name)
        if other is None:
            raise ConfigError(f"{live_path}: `$.reference_nodes` has no {rn.name!r}, a "
                              "reference node of the recording")
        if not _close(rn.position, other.position):
            i = live.reference_nodes.index(other)
            raise ConfigError(f"{live_path}: `$.reference_nodes[{i}].position` of {rn.name!r} "
                              f"is {other.position}; the recording surveyed it at {rn.position}")
    for formation in site.formations:
        other = live.formation_by_name.get(formation.name)
        if other is None:
            raise ConfigError(f"{live_path}: `$.formations` has no {formation.name!r}, a "
                              "formation of the recording")
        i = live.formations.index(other)
        if list(other.nodes) != list(formation.nodes):
            raise ConfigError(f"{live_path}: `$.formations[{i}].nodes` is {other.nodes}; the "
                              f"recording's {formation.name!r} is {formation.nodes}")
        for k, (mine, theirs) in enumerate(zip(formation.body_offsets, other.body_offsets)):
            if not _close(mine, theirs):
                raise ConfigError(f"{live_path}: `$.formations[{i}].body_offsets[{k}]` is "
                                  f"{theirs}; the recording's is {mine}")


def _close(a: Iterable[float], b: Iterable[float]) -> bool:
    return all(abs(x - y) <= POSITION_TOLERANCE_M for x, y in zip(a, b, strict=True))


def live_site_text(site: Site, gateway: str) -> str:
    """A live site file (TOML, shared/config.py's layout) for a recording's site, to run the
    fuser and the viewer on its replay. Nodes without a radio address in the recording get the
    lowest free ones; the one gateway is the replay's. A 2D site's node heights have no place
    in a live site file (the live fuser measures planar distances), so they are left out."""
    used = {n.address for n in (*site.reference_nodes, *site.mobile_nodes) if n.address is not None}
    free = (a for a in range(FIRST_ADDRESS, LAST_ADDRESS + 1) if a not in used)

    def address(node) -> int:
        return node.address if node.address is not None else next(free)

    lines = [f"# Live site file for the recording of site {site.site!r}, written by "
             "`cofuse replay --export-site`.",
             f"site = {json.dumps(site.site)}", f"dim = {site.dim}"]
    if site.has_heights:
        lines.insert(1, "# The recording's node heights (slant ranges) are not part of a live "
                        "site: the live fuser uses planar distances.")
    for rn in site.reference_nodes:
        lines += ["", "[[reference_nodes]]", f"name = {json.dumps(rn.name)}",
                  f"address = 0x{address(rn):04X}", f"position = {_floats(rn.position)}"]
    for mn in site.mobile_nodes:
        lines += ["", "[[mobile_nodes]]", f"name = {json.dumps(mn.name)}",
                  f"address = 0x{address(mn):04X}"]
    for formation in site.formations:
        offsets = ", ".join(_floats(o) for o in formation.body_offsets)
        lines += ["", "[[formations]]", f"name = {json.dumps(formation.name)}",
                  f"nodes = [{', '.join(json.dumps(n) for n in formation.nodes)}]",
                  f"body_offsets = [{offsets}]"]
    lines += ["", "[[gateways]]", f"name = {json.dumps(gateway)}"]
    return "\n".join(lines) + "\n"


def _floats(values: Iterable[float]) -> str:
    values = [float(v) for v in values]
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{values} has a value that is not a finite number")
    return "[" + ", ".join(repr(v) for v in values) + "]"
