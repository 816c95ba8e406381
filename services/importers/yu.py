"""Importer for the Yu (2022) Wi-Fi RTT/RSS + IMU data set: two phones walking at the same time
in a canteen with six access points, each phone with its own IMU and ground truth, plus a log
of the phone-to-phone link.

haiyaoyu, "RTT-Indoor-localization-data-set", GitHub (MIT licence, (c) 2022 haiyaoyu).

Input: DIR is the data set folder (holding `raw_data/<Scenario>/`) or a scenario folder itself:
  AP_idx_<Scenario>.csv        ,x,y              one row per access point AP1..AP6
  <circle>/<c>13.csv           phone M1: `M1 Time Stamp (ms)`, then per AP `True Distance (m),
  <circle>/<c>24.csv           RTT Distance (m), RTT std (m), RSS (dBm)`, IMU columns,
                               `Azimuth, Pitch, Roll`, `M? Ground Truth` as "[x, y]"
  <circle>/rtt-log-*.csv       `Time Stamp (ms), M1-M2 RTT Distance (m), RTT std (m), RSS (dBm)`

Output: one recording per circle, OUT/<scenario>-<circle> (e.g. OUT/canteen-1), with anchors
AP1..AP6, mobile nodes `m1` and `m2`, each alone in formation `phone1` / `phone2` (the phones
are 6-13 m apart, not a rigid carrier). Each phone's readings are rows received by that phone
from the AP; the phone-to-phone RSS is a row between `m1` (receiver) and `m2`.

Conversions, each a choice documented in docs/real-data.md:
- Time: every log has its own axis starting at 0 ms; they are taken as one axis (the data set's
  README says the alignment is approximate), ms converted to integer ns exactly (decimal).
- A reading is absent when its four AP values are all 0 (no measurement), or its RSS is 0.
- Attitude: the Android azimuth (clockwise from magnetic north) becomes the ENU yaw
  `pi/2 - azimuth`, which assumes the site's +y axis points north; roll and pitch are written as
  0 because the phone's tilt in the hand is not the carrier's (the walker stays level). With
  one node per formation the attitude does not move any node.
- RTT columns are not imported: cofuse fuses RSS.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from cofuse.services.importers.source_csv import column, decimal, read_table
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.site import Formation, MobileNode, ReferenceNode, Site

SOURCE = ("haiyaoyu, RTT-Indoor-localization-data-set, GitHub (commit 2b19c6c). "
          "Converted by `cofuse import yu`.")
LICENCE = "MIT, (c) 2022 haiyaoyu"
PHONES = {"M1": ("m1", "phone1"), "M2": ("m2", "phone2")}
_GROUND_TRUTH = re.compile(r"^\s*\[\s*([^,\]]+)\s*,\s*([^,\]]+)\s*\]\s*$")


@dataclass(frozen=True)
class ImportSummary:
    recording: Path
    readings: dict[str, int]
    """rows written per source: `m1`, `m2`, `link`."""
    skipped: dict[str, int]
    """readings absent in the source (no measurement), per source."""








def _ms_to_ns(path: Path, line: int, column_index: int, text: str) -> int:
    return int((decimal(path, line, column_index, text) * 1_000_000).to_integral_value())


def find_scenario(dataset: Path) -> Path:
    """The scenario folder (the one holding AP_idx_*.csv) in `dataset`."""
    if list(dataset.glob("AP_idx_*.csv")):
        return dataset
    candidates = sorted(p.parent for p in dataset.glob("raw_data/*/AP_idx_*.csv"))
    if len(candidates) != 1:
        found = ", ".join(str(c) for c in candidates) or "none"
        raise RecordingError(dataset, "expected one scenario folder with an AP_idx_*.csv "
                             f"(found: {found}); give the scenario folder itself")
    return candidates[0]


def build_site(scenario: Path) -> Site:
    (ap_file,) = scenario.glob("AP_idx_*.csv")
    header, rows = read_table(ap_file)
    x, y = column(ap_file, header, "x"), column(ap_file, header, "y")
    anchors = [ReferenceNode(name=row[0].strip(), position=[float(decimal(ap_file, line, x, row[x])),
                                                           float(decimal(ap_file, line, y, row[y]))])
               for line, row in rows]
    nodes = [MobileNode(name=node) for node, _ in PHONES.values()]
    formations = [Formation(name=formation, nodes=[node], body_offsets=[[0.0, 0.0]])
                  for node, formation in PHONES.values()]
    return Site(site=f"yu-{scenario.name.lower()}", dim=2, reference_nodes=anchors,
                mobile_nodes=nodes, formations=formations, source=SOURCE, licence=LICENCE)


def _phone_rows(path: Path, site: Site) -> tuple[str, list, int]:
    """(phone key, [(t_ns, kind, payload)], skipped readings) of one phone log."""
    header, rows = read_table(path)
    phone = header[0].split()[0]
    if phone not in PHONES or header[0] != f"{phone} Time Stamp (ms)":
        raise RecordingError(path, f"first column `{header[0]}` is not `M1 Time Stamp (ms)` or "
                             "`M2 Time Stamp (ms)`", line=1, column=1)
    node, formation = PHONES[phone]
    aps = [rn.name for rn in site.reference_nodes]
    groups = [[column(path, header, f"{ap} {field}") for field in
               ("True Distance (m)", "RTT Distance (m)", "RTT std (m)", "RSS (dBm)")] for ap in aps]
    azimuth = column(path, header, "Azimuth")
    truth = column(path, header, f"{phone} Ground Truth")
    events, skipped = [], 0
    for line, row in rows:
        t_ns = _ms_to_ns(path, line, 0, row[0])
        for ap, columns in zip(aps, groups):
            values = [decimal(path, line, c, row[c]) for c in columns]
            rss = float(values[3])
            if all(v == 0 for v in values) or rss == 0.0:
                skipped += 1
                continue
            events.append((t_ns, "rss", (node, ap, rss)))
        yaw = math.pi / 2 - float(decimal(path, line, azimuth, row[azimuth]))
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        events.append((t_ns, "attitude", (node, yaw)))
        match = _GROUND_TRUTH.match(row[truth])
        if not match:
            raise RecordingError(path, f"ground truth {row[truth]!r} is not \"[x, y]\"",
                                 line=line, column=truth + 1)
        position = [float(decimal(path, line, truth, match[k])) for k in (1, 2)]
        events.append((t_ns, "truth", (formation, position)))
    return node, events, skipped


def _link_rows(path: Path) -> tuple[list, int]:
    header, rows = read_table(path)
    t, rss_column = column(path, header, "Time Stamp (ms)"), column(path, header, "RSS (dBm)")
    events, skipped = [], 0
    for line, row in rows:
        rss = float(decimal(path, line, rss_column, row[rss_column]))
        if rss == 0.0:
            skipped += 1
            continue
        events.append((_ms_to_ns(path, line, t, row[t]), "rss",
                       (PHONES["M1"][0], PHONES["M2"][0], rss)))
    return events, skipped


def import_circle(circle: Path, site: Site, out: Path) -> ImportSummary:
    logs = sorted(p for p in circle.glob("*.csv") if not p.name.startswith("rtt-log"))
    links = sorted(circle.glob("rtt-log-*.csv"))
    if len(logs) != 2 or len(links) != 1:
        raise RecordingError(circle, "expected two phone logs and one rtt-log-*.csv, found "
                             f"{[p.name for p in logs + links]}")
    streams, readings, skipped = [], {}, {}
    for log in logs:
        node, events, missing = _phone_rows(log, site)
        streams.append(events)
        readings[node] = sum(kind == "rss" for _, kind, _ in events)
        skipped[node] = missing
    link_events, missing = _link_rows(links[0])
    streams.append(link_events)
    readings["link"], skipped["link"] = len(link_events), missing
    # One time axis for all three logs; a stable sort keeps each log's own order at equal times.
    merged = sorted((event for stream in streams for event in stream), key=lambda e: e[0])
    with RecordingWriter(out, site) as rec:
        for t_ns, kind, payload in merged:
            if kind == "rss":
                receiver, transmitter, rss = payload
                rec.write_rss(t_ns, receiver, transmitter, rss)
            elif kind == "attitude":
                node, yaw = payload
                rec.write_attitude(t_ns, node, 0.0, 0.0, yaw)
            else:
                formation, position = payload
                rec.write_truth(t_ns, formation, position)
    return ImportSummary(out, readings, skipped)


def import_yu(dataset: Path, out: Path) -> list[ImportSummary]:
    """One recording per circle folder of the scenario in `dataset`, OUT/<scenario>-<circle>."""
    scenario = find_scenario(dataset)
    site = build_site(scenario)
    circles = sorted(p for p in scenario.iterdir() if p.is_dir())
    if not circles:
        raise RecordingError(scenario, "no circle folders")
    return [import_circle(circle, site, out / f"{scenario.name.lower()}-{circle.name}")
            for circle in circles]
