"""A loaded recording read as the messages a live pipeline carries: its anchor readings as the
RssBatch messages a gateway would publish, grouped into rounds as the live coordinator groups
them, and the readings between formations, which no batch carries."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from cofuse.shared.messages import RssBatch
from cofuse.shared.recording.files import NO_SEQ
from cofuse.shared.recording.reader import Recording


def synchronous(recording: Recording) -> bool:
    """Whether the anchor readings of a recording without beacon_seq come in instants: at least
    half of them share their time and mobile node with another anchor's reading (a
    coordinator's round, a phone's scan), rather than arriving one at a time (independent
    scanners, whose clocks never agree to the nanosecond)."""
    site = recording.site
    table = recording.rss
    n_rn = len(site.reference_nodes)
    anchor = (table.receiver < n_rn) != (table.transmitter < n_rn)
    if not anchor.any():
        return True
    node = np.where(table.receiver >= n_rn, table.receiver, table.transmitter)[anchor]
    _, sizes = np.unique(np.stack([table.t_ns[anchor], node]), axis=1, return_counts=True)
    return int(np.sum(sizes[sizes >= 2])) * 2 >= int(anchor.sum())


def rss_batches(recording: Recording, gateway: str = "recording",
                grouping: Literal["auto", "sequence", "window"] = "auto") -> list[RssBatch]:
    """The anchor readings of rss.csv as the RssBatch messages a live gateway would publish, in
    time order.

    - With a beacon_seq column (and `grouping` auto or sequence), each mobile node's readings of
      one round form one batch (`beacon_seq` set, `rss_t_ns` each reading's time, `t_ns` the
      latest), however many readings of a link the round holds; rows whose beacon_seq is empty
      are readings of no round (as below).
    - Without one, a recording whose readings come in instants (`synchronous`, or `grouping`
      sequence) gives one batch per mobile node per instant, its round counted as the live
      coordinator does: a new round starts when a node reports a second time.
    - Otherwise (or `grouping` window), readings taken one at a time: one batch per mobile node
      per instant with no `beacon_seq`, which the tracker groups into windows of time.

    A reading between a mobile node and a reference node is a reading of that link whichever
    way the radio measured it (a phone hearing an access point, or an anchor hearing a tag): the
    path-loss model of a link does not depend on its direction. Readings between two mobile
    nodes of the same formation become the batch's `peer` columns."""
    table = recording.rss
    if grouping == "window":
        rounds = "none"
    elif table.beacon_seq is not None:
        rounds = "recorded"
    elif grouping == "sequence" or synchronous(recording):
        rounds = "counted"
    else:
        rounds = "none"
    site = recording.site
    n_rn = len(site.reference_nodes)
    names = site.node_names
    formation_of = site.formation_of_node
    counters: dict[str, _RoundCounter] = {}
    current: dict[str, tuple[int, int]] = {}
    """node -> (its seq, the key of its round in `pending`)."""
    pending: dict[tuple, _PendingBatch] = {}
    for k in range(len(table)):
        t = int(table.t_ns[k])
        rx, tx = int(table.receiver[k]), int(table.transmitter[k])
        if rx < n_rn and tx < n_rn:
            continue  # RN-RN: calibration data only
        if rx >= n_rn and tx >= n_rn:
            if formation_of[names[rx]].name != formation_of[names[tx]].name:
                continue  # between formations: see inter_formation_links()
            node, peer = names[tx], names[rx]
        else:
            node, peer = (names[tx], None) if tx >= n_rn else (names[rx], None)
        # One batch per node per round (recorded) or per node per instant (otherwise). A node's
        # rounds follow each other in time, so a change of its seq starts its next round (the
        # same seq again after a wrap or a reboot is another round).
        seq = int(table.beacon_seq[k]) if rounds == "recorded" else NO_SEQ
        if seq != NO_SEQ:
            if current.get(node, (None,))[0] != seq:
                current[node] = (seq, len(pending))
            key = current[node]
        else:
            key = (t, node, NO_SEQ)
        batch = pending.get(key)
        if batch is None:
            batch = pending[key] = _PendingBatch(node, t)
        batch.t_ns = max(batch.t_ns, t)
        if peer is None:
            batch.rn.append(names[rx] if rx < n_rn else names[tx])
            batch.rss.append(float(table.rss_dbm[k]))
            batch.rn_t.append(t)
        else:
            batch.peer.append(peer)
            batch.peer_rss.append(float(table.rss_dbm[k]))
    out = []
    # Instants in time order; a round when its last reading was taken (stable: file order).
    for key, batch in sorted(pending.items(), key=lambda item: item[1].t_ns):
        formation = formation_of[batch.node].name
        if rounds == "recorded" and key[-1] != NO_SEQ:
            seq, times = key[0], batch.rn_t
        elif rounds == "counted":
            seq, times = counters.setdefault(formation, _RoundCounter()).next(batch.node), []
        else:
            seq, times = None, []
        out.append(RssBatch(t_ns=batch.t_ns, gateway=gateway, formation=formation,
                            node=batch.node, beacon_seq=seq, rn=batch.rn, rss_dbm=batch.rss,
                            rss_t_ns=times if any(t != batch.t_ns for t in times) else [],
                            peer=batch.peer, peer_rss_dbm=batch.peer_rss))
    return out


class _PendingBatch:
    def __init__(self, node: str, t_ns: int) -> None:
        self.node = node
        self.t_ns = t_ns
        self.rn: list[str] = []
        self.rss: list[float] = []
        self.rn_t: list[int] = []
        self.peer: list[str] = []
        self.peer_rss: list[float] = []


class _RoundCounter:
    """Beacon rounds of a formation when the recording has no beacon_seq: a round ends when one
    of its nodes reports again. Counts modulo 2**16 like the coordinator's u16 sequence."""

    def __init__(self) -> None:
        self.seq = 0
        self.seen: set[str] = set()

    def next(self, node: str) -> int:
        if node in self.seen:
            self.seq = (self.seq + 1) % 65536
            self.seen.clear()
        self.seen.add(node)
        return self.seq


@dataclass(frozen=True)
class LinkReading:
    """One RSS reading between mobile nodes of two different formations."""

    t_ns: int
    node_a: str
    node_b: str
    rss_dbm: float


def inter_formation_links(recording: Recording) -> list[LinkReading]:
    """Readings between mobile nodes of different formations, in time order (node_a = the
    receiver)."""
    site = recording.site
    table = recording.rss
    n_rn = len(site.reference_nodes)
    names = site.node_names
    formation_of = site.formation_of_node
    links = []
    for k in np.nonzero((table.receiver >= n_rn) & (table.transmitter >= n_rn))[0]:
        a, b = names[table.receiver[k]], names[table.transmitter[k]]
        if formation_of[a].name != formation_of[b].name:
            links.append(LinkReading(int(table.t_ns[k]), a, b, float(table.rss_dbm[k])))
    return links
