"""ESPresense device reports (MQTT topic and JSON payload) → cofuse RSS readings, mapped through the
site file. Pure (no MQTT, no Zenoh), so every drop rule is testable on its own.

What ESPresense publishes, as read in its sources (firmware ESPresense/ESPresense at a6f1105e:
`reportDevice()` in src/main.cpp, `BleFingerprint::fill()` and `seen()` in src/BleFingerprint.cpp,
lib/filtering/AdaptivePercentileRSSI.h, include/defaults.h; companion
ESPresense/ESPresense-companion at 95cb8ea2: src/Models/DeviceMessage.cs and the subscriptions in
src/Services/MqttCoordinator.cs):

- topic `espresense/devices/{device_id}/{node_id}` (the companion subscribes to
  `espresense/devices/+/+`). `device_id` is ESPresense's id of the BLE device ("irk:<hex>",
  "iBeacon:<uuid>-<major>-<minor>", "apple:1005:9-26", or an alias the user gave it); `node_id` is
  the scanning node's room name, slugified. A third level (`.../{report_id}`) carries the result
  of a BLE query, not a reading, and is not subscribed to.
- payload, a JSON object: `mac`, `id`, `name` (when known), `rssi@1m` (the device's reference
  RSSI at 1 m), `rssi` (dBm), `rxAdj` (the node's receive adjustment, dB), `rssiVar`, `distance`
  and `var` (ESPresense's own log-distance range in m and its variance), `close`, `int` (mean ms
  between the device's advertisements), and for some sensors `mV`, `batt`, `temp`, `rh`, `irk`.
  The companion's `DeviceMessage` reads `distance`, `var`, `rssi`, `rxAdj`, `rssiVar`,
  `rssi@1m` and `name`.

This bridge takes only `rssi`: cofuse fits its own path-loss model with per-node offsets (`cofuse
calibrate`, `cofuse calibrate-offline`), so ESPresense's `distance` (from its own `rssi@1m` and
`absorption` setting) is not needed. In firmware from 2025 on, `rssi` is the median of the
node's readings of that device over a 15 s window after an IQR outlier cut, less `rxAdj`
(before March 2025 it was the last advertisement's RSSI). The payload carries **no timestamp**,
so a reading's time is when the bridge received it. A node reports a device at most every
`skip_ms` (default 5 s) unless ESPresense thinks it moved more than `skip_dist` (0.5 m), and not
beyond `max_dist` (16 m).

Drop reasons (each a Health counter, logged once), checked in this order:

- `bad_topic`          — not `{prefix}/devices/{device}/{node}` with both levels non-empty, or a
                         topic that is not UTF-8;
- `oversized_payload`  — more than MAX_PAYLOAD_BYTES (a real report is a few hundred bytes);
                         checked on receipt (`too_large`), so such a payload is never queued;
- `empty_payload`      — an empty message (how MQTT clears a retained message);
- `unknown_device`     — a device id that no mobile node of the site file has (a scanner hears
                         every phone, watch and TV in range: expect this counter to grow);
- `unknown_node`       — a node id that no reference node has;
- `bad_json`           — not UTF-8 JSON text, or not a JSON object (this includes the bare `nan`
                         that old firmware wrote for a missing value);
- `missing_rssi`       — no `rssi` field;
- `non_numeric_rssi`   — `rssi` is not a number (a string, null, true/false, a list...);
- `non_finite_rssi`    — `rssi` is NaN or ±Infinity (tokens some JSON writers emit) or overflows;
- `out_of_range_rssi`  — at or above 0 dBm or below -120 dBm: not a reading.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass

from cofuse.shared.messages import RssBatch
from cofuse.shared.service import Counters
from cofuse.shared.site import Site

DEFAULT_PREFIX = "espresense"
MAX_PAYLOAD_BYTES = 4096
RSS_MIN_DBM = -120.0
RSS_MAX_DBM = 0.0

DROP_REASONS = ("bad_topic", "oversized_payload", "empty_payload", "unknown_device", "unknown_node",
                "bad_json", "missing_rssi", "non_numeric_rssi", "non_finite_rssi",
                "out_of_range_rssi")


@dataclass(frozen=True, slots=True)
class Reading:
    """Reference node `rn` heard mobile node `node` (of `formation`) at `rss_dbm` at `t_ns`."""

    t_ns: int
    formation: str
    node: str
    rn: str
    rss_dbm: float


def too_large(payload: bytes) -> bool:
    return len(payload) > MAX_PAYLOAD_BYTES


def check_prefix(prefix: str) -> str:
    """`prefix` if it can stand before `/devices/+/+` in a subscription, else ValueError."""
    levels = prefix.split("/")
    if not prefix or any(not level for level in levels) or any(c in prefix for c in "+#"):
        raise ValueError(f"topic prefix {prefix!r} must be one or more non-empty topic levels "
                         "without '+' or '#' (ESPresense's is 'espresense')")
    return prefix


class DeviceReportTranslator:
    """Turns each ESPresense device report into a Reading (or None, counted by reason)."""

    def __init__(self, site: Site, counters: Counters, prefix: str = DEFAULT_PREFIX) -> None:
        self.counters = counters
        self.prefix = check_prefix(prefix)
        self._head = f"{self.prefix}/devices/"
        # A node without `espresense_id` goes by its name (shared/config.py).
        self._rn = {rn.espresense_id or rn.name: rn.name for rn in site.reference_nodes}
        self._mn = {mn.espresense_id or mn.name: (mn.name, site.formation_of_node[mn.name].name)
                    for mn in site.mobile_nodes}

    @property
    def subscription(self) -> str:
        """The MQTT topic filter of every device report (the companion's, under `prefix`)."""
        return f"{self._head}+/+"

    def translate(self, topic: str, payload: bytes, t_ns: int) -> Reading | None:
        """The reading in one MQTT message received at `t_ns`, or None (counted)."""
        ids = self._ids(topic)
        if ids is None:
            self.counters.drop("bad_topic", repr(topic))
            return None
        device_id, node_id = ids
        if not payload:
            self.counters.drop("empty_payload", topic)
            return None
        mobile = self._mn.get(device_id)
        if mobile is None:
            self.counters.drop("unknown_device", f"{device_id!r} is no mobile node's espresense_id")
            return None
        rn = self._rn.get(node_id)
        if rn is None:
            self.counters.drop("unknown_node", f"{node_id!r} is no reference node's espresense_id")
            return None
        rss = self._rssi(payload, topic)
        if rss is None:
            return None
        node, formation = mobile
        return Reading(t_ns=t_ns, formation=formation, node=node, rn=rn, rss_dbm=rss)

    def _ids(self, topic: str) -> tuple[str, str] | None:
        if not topic.startswith(self._head):
            return None
        levels = topic[len(self._head):].split("/")
        if len(levels) != 2 or not all(levels):
            return None
        return levels[0], levels[1]

    def _rssi(self, payload: bytes, topic: str) -> float | None:
        try:
            report = json.loads(payload)  # also accepts NaN/Infinity, counted below by name
        except (ValueError, RecursionError) as exc:  # not UTF-8, not JSON, nested too deep
            self.counters.drop("bad_json", f"{topic}: {exc}")
            return None
        if not isinstance(report, dict):
            self.counters.drop("bad_json", f"{topic}: a JSON {type(report).__name__}, not an object")
            return None
        if "rssi" not in report:
            self.counters.drop("missing_rssi", topic)
            return None
        rss = report["rssi"]
        # bool is an int in Python, but `true` is not a signal strength.
        if isinstance(rss, bool) or not isinstance(rss, (int, float)):
            self.counters.drop("non_numeric_rssi", f"{topic}: rssi is {rss!r}")
            return None
        try:
            rss = float(rss)
        except OverflowError:  # an integer literal beyond any float
            rss = math.inf
        if not math.isfinite(rss):
            self.counters.drop("non_finite_rssi", f"{topic}: rssi is {rss}")
            return None
        if not RSS_MIN_DBM <= rss < RSS_MAX_DBM:
            self.counters.drop("out_of_range_rssi", f"{topic}: rssi is {rss} dBm")
            return None
        return rss


def batches(readings: Iterable[Reading], gateway: str) -> list[RssBatch]:
    """The readings as RssBatch messages of independent receivers (`beacon_seq` None): one per
    mobile node, readings in arrival order. A lone reading is taken at the batch's `t_ns`;
    several carry their own times in `rss_t_ns`, and `t_ns` is the latest."""
    by_node: dict[str, list[Reading]] = {}
    for reading in readings:
        by_node.setdefault(reading.node, []).append(reading)
    out = []
    for node, group in by_node.items():
        times = [r.t_ns for r in group]
        out.append(RssBatch(t_ns=max(times), gateway=gateway, formation=group[0].formation,
                            node=node, beacon_seq=None, rn=[r.rn for r in group],
                            rss_dbm=[r.rss_dbm for r in group],
                            rss_t_ns=times if len(group) > 1 else []))
    return out
