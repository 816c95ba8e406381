"""Importer for the Kolakowski (2021) BLE data set: six anchors in a flat, a tag on a robot with
LiDAR-SLAM ground truth.

M. Kolakowski, "Automated Calibration of RSS Fingerprinting Based Systems Using a Mobile Robot
and Machine Learning", Sensors 21, 6270 (2021), doi:10.3390/s21186270; data set
doi:10.5281/zenodo.5457591, CC BY 4.0.

Input (the data set's own layout, see its README):
  anchors.csv                    id,x,y,z
  layout.csv                     x,y: the flat's outer walls, written as the floor outline
  calibration/calibration_df.csv ,ts,x,heading,y,rssi_1..rssi_6   (4104 fingerprints)
  tests/test_robot_df.csv        ,ts,x,heading,y,rssi_1..rssi_6   (the 352 s robot run)

Output: OUT/calibration and OUT/robot, two recordings of one site with anchors `anchor1`..`anchor6`
(the data set's renumbered ids) and one formation `robot` carrying one tag `tag`.

Geometry: the anchors are 1.85-2.62 m high and the tag rides 1.3 m high on the robot's mast.
Three sites are offered: `3d` (default) tracks x, y, z; `2d-flat` tracks x, y with horizontal
distances; `2d-heights` tracks x, y with the slant range sqrt(horizontal² + Δh²) from the known
heights. Tracking the calibration fingerprints (never the test run) and scoring x, y against
the LiDAR truth, `3d` did best: the free height absorbs the anchors' weak signal straight below
them, which no log-distance fit captures — so its z is not a usable height, only its x, y are
(`cofuse track --error horizontal`). The physically exact slant range did worst of the three.
docs/real-data.md has the figures.

The RSSI cells are already averaged over the anchors' two antenna modules; an empty cell is a
missing packet and gives no row. `ts` is printed in floating-point notation; it is parsed as a
decimal so that the nanoseconds written are the ones printed. The robot's heading is LiDAR
ground truth, not an IMU reading, so it is not written as attitude (a one-node formation does
not need one).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from cofuse.services.importers.source_csv import column, decimal, read_table
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.site import Formation, MobileNode, ReferenceNode, Site

TAG_HEIGHT_M = 1.3
Geometry = Literal["2d-heights", "3d", "2d-flat"]
GEOMETRIES: tuple[Geometry, ...] = ("3d", "2d-flat", "2d-heights")
SOURCE = ("M. Kolakowski, BLE RSS dataset for fingerprinting radio map calibration, "
          "doi:10.5281/zenodo.5457591; paper: Sensors 21, 6270 (2021), doi:10.3390/s21186270. "
          "Converted by `cofuse import kolakowski`.")
LICENCE = "CC BY 4.0 (https://creativecommons.org/licenses/by/4.0/)"
FORMATION = "robot"
TAG = "tag"

PARTS = {"calibration": Path("calibration/calibration_df.csv"),
         "robot": Path("tests/test_robot_df.csv")}


@dataclass(frozen=True)
class ImportSummary:
    recording: Path
    epochs: int
    readings: int
    missing: int








def build_site(dataset: Path, geometry: Geometry) -> Site:
    """The site of both recordings: 2D with the nodes' heights (slant ranges), 3D (the tag's
    height is then a state), or 2D ignoring heights."""
    path = dataset / "anchors.csv"
    header, rows = read_table(path)
    cols = [column(path, header, c) for c in ("id", "x", "y", "z")]
    anchors = []
    for line, row in rows:
        ident = row[cols[0]].strip()
        x, y, z = (float(decimal(path, line, c, row[c])) for c in cols[1:])
        if geometry == "3d":
            anchors.append(ReferenceNode(name=f"anchor{ident}", position=[x, y, z]))
        elif geometry == "2d-heights":
            anchors.append(ReferenceNode(name=f"anchor{ident}", position=[x, y], height=z))
        else:
            anchors.append(ReferenceNode(name=f"anchor{ident}", position=[x, y]))
    outline = _outline(dataset / "layout.csv")
    tag = MobileNode(name=TAG, height=TAG_HEIGHT_M if geometry == "2d-heights" else None)
    dim = 3 if geometry == "3d" else 2
    return Site(site="kolakowski-flat", dim=dim, reference_nodes=anchors,
                mobile_nodes=[tag], formations=[Formation(name=FORMATION, nodes=[TAG],
                                                          body_offsets=[[0.0] * dim])],
                outline=outline, source=SOURCE, licence=LICENCE)


def _outline(path: Path) -> list[list[float]]:
    """The flat's walls (layout.csv, a closed polyline of x, y vertices) as the floor outline."""
    header, rows = read_table(path)
    x, y = column(path, header, "x"), column(path, header, "y")
    vertices = [[float(decimal(path, line, x, row[x])), float(decimal(path, line, y, row[y]))]
                for line, row in rows]
    if len(vertices) > 1 and vertices[0] == vertices[-1]:
        vertices.pop()
    return vertices


def _convert(source: Path, out: Path, site: Site) -> ImportSummary:
    header, rows = read_table(source)
    ts, x, y = (column(source, header, c) for c in ("ts", "x", "y"))
    anchors = [rn.name for rn in site.reference_nodes]
    rssi = [column(source, header, f"rssi_{name.removeprefix('anchor')}") for name in anchors]
    readings = missing = 0
    with RecordingWriter(out, site) as rec:
        for line, row in rows:
            t_ns = int(decimal(source, line, ts, row[ts]))
            for anchor, c in zip(anchors, rssi):
                text = row[c].strip()
                if not text:
                    missing += 1
                    continue
                rec.write_rss(t_ns, anchor, TAG, float(decimal(source, line, c, text)))
                readings += 1
            position = [float(decimal(source, line, c, row[c])) for c in (x, y)]
            if site.dim == 3:
                position.append(TAG_HEIGHT_M)
            rec.write_truth(t_ns, FORMATION, position)
    return ImportSummary(out, len(rows), readings, missing)


def import_kolakowski(dataset: Path, out: Path, geometry: Geometry = "3d"
                      ) -> list[ImportSummary]:
    """Write OUT/calibration and OUT/robot from the data set folder `dataset`."""
    site = build_site(dataset, geometry)
    return [_convert(dataset / relative, out / name, site) for name, relative in PARTS.items()]
