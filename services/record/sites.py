"""The site a recording moves with. A recording's site.toml and the live site file are one schema
(shared/site.py); what differs is what belongs to one machine's hardware rather than to the
building: the gateways and their serial ports.

`cofuse record` writes the live site without its gateways as the recording's site; `cofuse
replay` checks that a live site it publishes into describes the recording's nodes, or writes a
live site file with the replay's gateway for a recording that came from elsewhere.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import msgspec
from cofuse.shared.config import ConfigError
from cofuse.shared.site import Gateway, Site

# Node positions written by `cofuse record` are exact; a hand-made live site file that agrees with
# the recording to a micrometre is the same survey.
POSITION_TOLERANCE_M = 1e-6


def recording_site(live: Site, source: str) -> Site:
    """The recording site.toml of the live site `live`: every node, formation, address, height
    and the outline, and where the data came from; no gateways (the recording format does not
    keep them)."""
    return msgspec.structs.replace(live, source=source, gateways=[])


def replay_site(site: Site, gateway: str) -> Site:
    """A live site file's content for a recording's site: the same site, with the one gateway
    the replay publishes as."""
    return msgspec.structs.replace(site, gateways=[Gateway(name=gateway)])


def check_compatible(site: Site, live: Site, live_path: Path | str) -> None:
    """ConfigError (naming the live file and key) unless `live` has the recording's reference
    nodes at the same positions and heights and its formations with the same nodes, body
    offsets and heights — what a fuser needs to make of the replayed readings what the
    recording's own site says."""
    if live.dim != site.dim:
        raise ConfigError(f"{live_path}: `$.dim` is {live.dim} but the recording is {site.dim}-D")
    if live.has_heights != site.has_heights:
        recorded, live_has = ("gives", "does not") if site.has_heights else ("gives no", "does")
        raise ConfigError(f"{live_path}: `$.reference_nodes[0].height`: the recording's site "
                          f"{recorded} node heights (slant ranges) and this one {live_has}")
    for rn in site.reference_nodes:
        other = live.rn_by_name.get(rn.name)
        if other is None:
            raise ConfigError(f"{live_path}: `$.reference_nodes` has no {rn.name!r}, a "
                              "reference node of the recording")
        i = live.reference_nodes.index(other)
        if not _close(rn.position, other.position):
            raise ConfigError(f"{live_path}: `$.reference_nodes[{i}].position` of {rn.name!r} "
                              f"is {other.position}; the recording surveyed it at {rn.position}")
        if site.has_heights and not _close([rn.height], [other.height]):
            raise ConfigError(f"{live_path}: `$.reference_nodes[{i}].height` of {rn.name!r} is "
                              f"{other.height}; the recording's is {rn.height}")
    mn_index = {mn.name: i for i, mn in enumerate(live.mobile_nodes)}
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
        if site.has_heights:
            for node in formation.nodes:
                mine, theirs = site.mn_heights[node], live.mn_heights[node]
                if not _close([mine], [theirs]):
                    raise ConfigError(f"{live_path}: `$.mobile_nodes[{mn_index[node]}].height` "
                                      f"of {node!r} is {theirs}; the recording's is {mine}")


def _close(a: Iterable[float], b: Iterable[float]) -> bool:
    return all(abs(x - y) <= POSITION_TOLERANCE_M for x, y in zip(a, b, strict=True))
