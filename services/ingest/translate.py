"""MT frames from one coordinator → cofuse wire messages, with addresses mapped through the site
file. Pure (no port, no Zenoh), so every drop rule is testable on its own.

Drop reasons (each a Health counter, logged once):

- `other_command`     — an MT frame that is not AF_INCOMING_MSG (SYS/ZDO traffic of the stack);
- `malformed_af`      — an AF_INCOMING_MSG whose length fits neither layout;
- `unknown_cluster`   — application data of a ClusterId other than 0xFC01/0xFC02;
- `malformed_payload` — a cofuse payload with a wrong version or length;
- `unknown_address`   — a sender, or a node in a reading, that the site file does not know;
- `wrong_sender`      — 0xFC01 not from a mobile node, or 0xFC02 not from a reference node;
- `foreign_peer`      — an MN reporting a node of another formation (not a rigid link);
- `coincident_nodes`  — an RN reporting itself, or one surveyed at the same position;
- `out_of_range_rss`  — a reading at or above 0 dBm or below -120 dBm (not a reading);
- `empty_batch`       — a frame that carried no usable reading.
"""

from __future__ import annotations

from cofuse.shared import mt
from cofuse.shared.messages import CalibrationSamples, RssBatch
from cofuse.shared.service import Counters
from cofuse.shared.site import Site


class FrameTranslator:
    def __init__(self, site: Site, gateway: str, counters: Counters) -> None:
        self.site = site
        self.gateway = gateway
        self.counters = counters

    def translate(self, frame: mt.MtFrame, t_ns: int) -> RssBatch | CalibrationSamples | None:
        """The message carried by `frame`, or None (counted) if it carries none."""
        if not frame.is_af_incoming_msg:
            self.counters.drop("other_command", f"MT command 0x{frame.cmd0:02X} 0x{frame.cmd1:02X}")
            return None
        try:
            message = mt.decode_af_incoming_msg(frame.data)
        except mt.MtError as exc:
            self.counters.drop("malformed_af", str(exc))
            return None
        if message.cluster_id not in (mt.CLUSTER_MN_RSS, mt.CLUSTER_RN_RSS):
            self.counters.drop("unknown_cluster", f"ClusterId 0x{message.cluster_id:04X}")
            return None
        try:
            payload = mt.decode_rss_payload(message.data)
        except mt.MtError as exc:
            self.counters.drop("malformed_payload", str(exc))
            return None
        if payload.out_of_range:
            self.counters.drop("out_of_range_rss", f"from 0x{message.src_addr:04X}",
                               n=payload.out_of_range)
        if message.cluster_id == mt.CLUSTER_MN_RSS:
            return self._rss_batch(message.src_addr, payload, t_ns)
        return self._calibration(message.src_addr, payload, t_ns)

    def _sender_known(self, address: int, table: dict, role: str) -> bool:
        if address in table:
            return True
        if address in self.site.rn_by_address or address in self.site.mn_by_address:
            self.counters.drop("wrong_sender", f"0x{address:04X} is not a {role}")
        else:
            self.counters.drop("unknown_address", f"sender 0x{address:04X}")
        return False

    def _rss_batch(self, src: int, payload: mt.RssPayload, t_ns: int) -> RssBatch | None:
        site = self.site
        if not self._sender_known(src, site.mn_by_address, "mobile node"):
            return None
        node = site.mn_by_address[src].name
        formation = site.formation_of_node[node]
        rn, rss_dbm, peer, peer_rss = [], [], [], []
        for address, rss in payload.readings:
            if address in site.rn_by_address:
                rn.append(site.rn_by_address[address].name)
                rss_dbm.append(float(rss))
            elif address in site.mn_by_address:
                other = site.mn_by_address[address].name
                if other in formation.nodes and other != node:
                    peer.append(other)
                    peer_rss.append(float(rss))
                else:
                    self.counters.drop("foreign_peer", f"{node} reported {other}")
            else:
                self.counters.drop("unknown_address", f"reading of 0x{address:04X} from {node}")
        if not rn and not peer:
            self.counters.drop("empty_batch", f"beacon {payload.beacon_seq} of {node}")
            return None
        return RssBatch(t_ns=t_ns, gateway=self.gateway, formation=formation.name, node=node,
                        beacon_seq=payload.beacon_seq, rn=rn, rss_dbm=rss_dbm, peer=peer,
                        peer_rss_dbm=peer_rss)

    def _calibration(self, src: int, payload: mt.RssPayload, t_ns: int) -> CalibrationSamples | None:
        site = self.site
        if not self._sender_known(src, site.rn_by_address, "reference node"):
            return None
        receiver = site.rn_by_address[src]
        index = site.node_index
        tx, rx, distance, rss_dbm = [], [], [], []
        for address, rss in payload.readings:
            transmitter = site.rn_by_address.get(address)
            if transmitter is None:
                self.counters.drop("unknown_address",
                                   f"reading of 0x{address:04X} from {receiver.name}")
                continue
            d = site.rn_distance(index[transmitter.name], index[receiver.name])
            if d <= 0:
                self.counters.drop("coincident_nodes", f"{transmitter.name} and {receiver.name}")
                continue
            tx.append(transmitter.name)
            rx.append(receiver.name)
            distance.append(d)
            rss_dbm.append(float(rss))
        if not tx:
            self.counters.drop("empty_batch", f"report {payload.beacon_seq} of {receiver.name}")
            return None
        return CalibrationSamples(t_ns=t_ns, gateway=self.gateway, beacon_seq=payload.beacon_seq,
                                  tx=tx, rx=rx, distance_m=distance, rss_dbm=rss_dbm)
