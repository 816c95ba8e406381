"""Convert a public RSS data set into cofuse recordings (docs/recording-format.md), ready for
`cofuse calibrate-offline` and `cofuse track`.

  cofuse import kolakowski DIR OUT   BLE, 6 anchors in a flat, robot with LiDAR truth
                                     (CC BY 4.0, doi:10.5281/zenodo.5457591) -> OUT/calibration,
                                     OUT/robot
  cofuse import yu DIR OUT           Wi-Fi RSS + IMU of two phones walking together (MIT)
                                     -> one recording per circle, OUT/canteen-1, ...

DIR is the data set folder as published (or as copied in ../shared/data/). Exit code 2 when the
input is not in the expected layout, with the file, line and column at fault.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cofuse.services.importers.kolakowski import GEOMETRIES, import_kolakowski
from cofuse.services.importers.yu import import_yu
from cofuse.shared.recording.files import RecordingError

EXIT_INPUT = 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset", required=True, metavar="DATASET")
    kolakowski = sub.add_parser(
        "kolakowski", help="Kolakowski 2021 BLE robot data set -> OUT/calibration, OUT/robot",
        description="Writes OUT/calibration (the 4104 calibration fingerprints) and OUT/robot "
                    "(the 352 s robot test run), both with the LiDAR ground truth.")
    kolakowski.add_argument("dir", type=Path, help="the data set folder (has anchors.csv)")
    kolakowski.add_argument("out", type=Path, help="output folder for the two recordings")
    kolakowski.add_argument(
        "--geometry", choices=GEOMETRIES, default="3d",
        help="3d (default, tracked x, y best on the calibration set; its z is not a usable "
             "height): x, y, z; 2d-flat: x, y with horizontal distances; 2d-heights: x, y with "
             "slant ranges from the anchor heights and the tag's 1.3 m")
    yu = sub.add_parser(
        "yu", help="Yu 2022 two-phone Wi-Fi data set -> one recording per circle",
        description="Writes one recording per circle, each phone a one-node formation "
                    "(phone1/m1, phone2/m2) with the phone-to-phone RSS as a link between them.")
    yu.add_argument("dir", type=Path, help="the data set folder (has raw_data/<Scenario>/) or "
                                           "a scenario folder")
    yu.add_argument("out", type=Path, help="output folder for the recordings")


def run(args: argparse.Namespace) -> int:
    try:
        if args.dataset == "kolakowski":
            for s in import_kolakowski(args.dir, args.out, args.geometry):
                print(f"{s.recording}: {s.epochs} epochs, {s.readings} readings, "
                      f"{s.missing} missing packets")
        else:
            for s in import_yu(args.dir, args.out):
                counts = ", ".join(f"{k} {v} (absent {s.skipped[k]})"
                                   for k, v in s.readings.items())
                print(f"{s.recording}: readings {counts}")
    except RecordingError as exc:
        print(f"cofuse import: {exc}", file=sys.stderr)
        return EXIT_INPUT
    return 0
