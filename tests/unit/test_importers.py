"""`cofuse import kolakowski|yu` on the small derived fixtures (tests/fixtures, with their
licences), and on the whole data sets when a copy sits beside the checkout."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cofuse.services import cli
from cofuse.services.importers.kolakowski import import_kolakowski
from cofuse.services.importers.yu import import_yu
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.reader import load_recording

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
KOLAKOWSKI = FIXTURES / "kolakowski2021"
YU = FIXTURES / "yu2022"



def test_kolakowski_gives_a_calibration_and_a_robot_recording(tmp_path, capsys):
    assert cli.main(["import", "kolakowski", str(KOLAKOWSKI), str(tmp_path)]) == 0
    assert "robot: 60 epochs" in capsys.readouterr().out
    calibration = load_recording(tmp_path / "calibration")
    robot = load_recording(tmp_path / "robot")
    site = robot.site
    assert site == calibration.site and site.dim == 3 and not site.has_heights
    assert site.rn_names == tuple(f"anchor{i}" for i in range(1, 7))
    assert site.rn_positions[0].tolist() == [5.48, 2.41, 2.08]
    assert site.outline_vertices.shape == (37, 2)              # layout.csv, closing vertex dropped
    assert "CC BY 4.0" in site.licence and "10.5281/zenodo.5457591" in site.source
    # First row: ts 1.628008099976e+18 -> exact nanoseconds, six readings, the truth.
    assert robot.rss.t_ns[0] == 1_628_008_099_976_000_000
    assert robot.rss.rss_dbm[:2].tolist() == [-72.55489532554688, -53.885873928696405]
    assert len(robot.rss) == 360 and robot.truth["robot"].values.shape == (60, 3)
    assert robot.truth["robot"].values[0].tolist() == [0.6006951244305299, 5.820121011030072, 1.3]
    # Calibration row 3 has two empty cells: missing packets give no row.
    assert len(calibration.rss) == 600 - np.count_nonzero(
        [c == "" for line in (KOLAKOWSKI / "calibration" / "calibration_df.csv").read_text()
         .splitlines()[1:] for c in line.split(",")[5:]])


def test_kolakowski_geometries(tmp_path):
    import_kolakowski(KOLAKOWSKI, tmp_path / "h", "2d-heights")
    import_kolakowski(KOLAKOWSKI, tmp_path / "f", "2d-flat")
    heights = load_recording(tmp_path / "h" / "robot").site
    assert heights.dim == 2 and heights.has_heights and heights.rn_heights[0] == 2.08
    assert heights.mn_heights == {"tag": 1.3}
    flat = load_recording(tmp_path / "f" / "robot")
    assert flat.site.dim == 2 and not flat.site.has_heights
    assert flat.site.rn_positions[0].tolist() == [5.48, 2.41]
    assert flat.truth["robot"].values.shape == (60, 2)


def test_kolakowski_input_errors_name_file_and_line(tmp_path):
    broken = tmp_path / "in"
    (broken / "calibration").mkdir(parents=True)
    (broken / "tests").mkdir()
    for name in ("anchors.csv", "layout.csv", "calibration/calibration_df.csv"):
        (broken / name).write_bytes((KOLAKOWSKI / name).read_bytes())
    rows = (KOLAKOWSKI / "tests" / "test_robot_df.csv").read_text().splitlines()
    rows[4] = rows[4].replace("-59.596373105057566", "loud")
    (broken / "tests" / "test_robot_df.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError) as caught:
        import_kolakowski(broken, tmp_path / "out")
    assert caught.value.line == 5 and caught.value.column == 9
    assert cli.main(["import", "kolakowski", str(broken), str(tmp_path / "out")]) == 2


def test_yu_gives_one_recording_per_circle_with_two_phone_formations(tmp_path, capsys):
    assert cli.main(["import", "yu", str(YU), str(tmp_path)]) == 0
    assert "canteen-1" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["canteen-1", "canteen-2"]
    rec = load_recording(tmp_path / "canteen-1")
    site = rec.site
    assert [f.name for f in site.formations] == ["phone1", "phone2"]
    assert [f.nodes for f in site.formations] == [["m1"], ["m2"]]
    assert site.rn_names == tuple(f"AP{i}" for i in range(1, 7))
    assert site.rn_positions[3].tolist() == [-7.74, 1.135]
    names = site.node_names
    pairs = {(names[r], names[t]) for r, t in zip(rec.rss.receiver, rec.rss.transmitter)}
    assert ("m1", "AP1") in pairs and ("m2", "AP6") in pairs and ("m1", "m2") in pairs
    # M1's first row at 0 ms: RSS to AP1 -62 dBm, azimuth 0.49207133 rad, truth [-2.4, -14.43].
    first = (rec.rss.t_ns == 0) & (rec.rss.receiver == names.index("m1"))
    assert rec.rss.rss_dbm[first][0] == -62.0
    yaw = rec.attitude["m1"].values[0]
    assert yaw[:2].tolist() == [0.0, 0.0]
    assert yaw[2] == pytest.approx(math.pi / 2 - 0.49207133)
    assert rec.truth["phone1"].values[0].tolist() == [-2.4, -14.43]
    assert rec.attitude["m1"].t_ns[1] == 247_058_722                  # 247.058722 ms


def test_yu_skips_absent_measurements(tmp_path):
    summaries = import_yu(YU, tmp_path)
    for s in summaries:
        assert s.readings["m1"] + s.skipped["m1"] == 25 * 6
        assert s.readings["m2"] + s.skipped["m2"] == 25 * 6
        assert s.readings["link"] == 25
    assert sum(s.skipped["m2"] for s in summaries) > 0   # all-zero rows in the phone-2 logs


def test_yu_refuses_an_unknown_layout(tmp_path):
    with pytest.raises(RecordingError, match="AP_idx"):
        import_yu(tmp_path, tmp_path / "out")


def test_whole_data_sets_import_with_the_documented_counts(tmp_path, full_dataset):
    kolakowski = full_dataset("kolakowski2021_ble_robot_CCBY4")
    yu = full_dataset("yu2022_wifi_rtt_rss_imu_2phones_MIT")
    calibration, robot = import_kolakowski(kolakowski, tmp_path / "k")
    assert (calibration.epochs, calibration.readings, calibration.missing) == (4104, 22277, 2347)
    assert (robot.epochs, robot.readings, robot.missing) == (719, 4314, 0)
    rec = load_recording(tmp_path / "k" / "robot")
    assert (rec.rss.t_ns[-1] - rec.rss.t_ns[0]) / 1e9 == pytest.approx(352.0, abs=0.01)
    circles = import_yu(yu, tmp_path / "y")
    assert [s.readings["link"] for s in circles] == [471, 198]
    assert [s.readings["m1"] for s in circles] == [6284, 8169]
