"""`cofuse calibrate-offline` and `cofuse track` end to end on the derived fixtures; the whole
Kolakowski run when a copy of the data sits beside the checkout."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from cofuse.services import cli
from cofuse.services.importers.kolakowski import import_kolakowski
from cofuse.services.importers.yu import import_yu
from cofuse.shared.messages import PathLossModelMsg
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.tracking.settings import TrackingSettings

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
RERUN = Path(sys.executable).with_name("rerun")
JSON_KEYS = {"epochs", "mean_error_m", "rmse_m", "p50_m", "p90_m", "p95_m", "over_2m_fraction",
             "nls_mean_error_m", "nls_p90_m", "centroid_mean_error_m", "centroid_p90_m"}


@pytest.fixture(scope="module")
def kolakowski(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("kolakowski")
    import_kolakowski(FIXTURES / "kolakowski2021", out)
    assert cli.main(["calibrate-offline", str(out / "calibration"), "--out",
                     str(out / "model.json")]) == 0
    return out


def test_calibrate_offline_writes_the_wire_model_with_offsets(kolakowski, capsys):
    model = msgspec.json.decode((kolakowski / "model.json").read_bytes(), type=PathLossModelMsg)
    assert model.kind == "log" and 1.0 < model.n < 4.0 and model.sigma > 0
    assert set(model.rx_offsets) == {f"anchor{i}" for i in range(1, 7)}
    assert model.tx_offsets == {"tag": 0.0}
    assert model.n_samples == len(load_recording(kolakowski / "calibration").rss)
    assert model.t_ns == model.fitted_at_ns == int(
        load_recording(kolakowski / "calibration").rss.t_ns[-1])
    again = kolakowski / "again.json"
    assert cli.main(["calibrate-offline", str(kolakowski / "calibration"), "--out", str(again)]) == 0
    assert again.read_bytes() == (kolakowski / "model.json").read_bytes()   # reproducible
    out = capsys.readouterr().out
    assert "model comparison" in out and "paper log" in out and "this fit" in out


def test_track_reports_and_writes_every_output(kolakowski, tmp_path, capsys):
    args = ["track", str(kolakowski / "robot"), "--model", str(kolakowski / "model.json"),
            "--error", "horizontal", "--out", str(tmp_path / "e.csv"), "--json", str(tmp_path / "r.json"),
            "--plot", str(tmp_path / "r.png"), "--rerun-save", str(tmp_path / "r.rrd")]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    for label in ("cofuse EKF", "NLS multilateration", "weighted centroid"):
        assert label in printed
    report = json.loads((tmp_path / "r.json").read_text())
    assert JSON_KEYS <= set(report)
    assert report["epochs"] == 60
    assert 0 < report["mean_error_m"] < 10 and report["p50_m"] <= report["p90_m"] <= report["p95_m"]
    defaults = TrackingSettings()
    assert report["settings"]["q"] == defaults.q and report["settings"]["robust"] == defaults.robust
    assert report["settings"]["error"] == "horizontal"
    with (tmp_path / "e.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 60 and {"t_ns", "formation", "x", "y", "z"} <= set(rows[0])
    assert rows[0]["formation"] == "robot" and rows[0]["z"] != ""
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "r.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    assert cli.main(args[:6] + ["--out", str(tmp_path / "e2.csv")]) == 0
    assert (tmp_path / "e2.csv").read_bytes() == (tmp_path / "e.csv").read_bytes()


def test_track_scores_what_the_truth_can_tell_by_default(kolakowski, tmp_path, capsys):
    # The imported robot's truth has one height (the mast's): the default report is horizontal,
    # and says so; --error full still counts the free height's error.
    figures = {}
    for name, extra in (("auto", []), ("full", ["--error", "full"]),
                        ("horizontal", ["--error", "horizontal"])):
        path = tmp_path / f"{name}.json"
        assert cli.main(["track", str(kolakowski / "robot"), "--model",
                         str(kolakowski / "model.json"), "--json", str(path)] + extra) == 0
        figures[name] = json.loads(path.read_text())
    printed = capsys.readouterr().out
    assert figures["auto"]["settings"]["error"] == "horizontal"
    assert figures["auto"]["mean_error_m"] == figures["horizontal"]["mean_error_m"]
    assert figures["full"]["mean_error_m"] > figures["horizontal"]["mean_error_m"]
    assert printed.count("error in x, y only (--error auto") == 1


def test_a_2d_site_with_heights_publishes_no_height(tmp_path):
    import_kolakowski(FIXTURES / "kolakowski2021", tmp_path, geometry="2d-heights")
    assert cli.main(["calibrate-offline", str(tmp_path / "calibration"), "--out",
                     str(tmp_path / "model.json")]) == 0
    assert cli.main(["track", str(tmp_path / "robot"), "--model", str(tmp_path / "model.json"),
                     "--out", str(tmp_path / "e.csv"), "--json", str(tmp_path / "r.json")]) == 0
    with (tmp_path / "e.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and all(row["z"] == "" and row["vz"] == "" and row["x"] != "" for row in rows)
    # A 2D site's error is its x, y whatever --error auto finds.
    assert json.loads((tmp_path / "r.json").read_text())["settings"]["error"] == "full"


def test_track_uses_the_recordings_model_and_needs_one(kolakowski, tmp_path, capsys):
    rec = tmp_path / "robot"
    shutil.copytree(kolakowski / "robot", rec)
    assert cli.main(["track", str(rec)]) == 2
    assert "no model.json" in capsys.readouterr().err
    shutil.copy(kolakowski / "model.json", rec / "model.json")
    assert cli.main(["track", str(rec), "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text())["settings"]["model"].endswith("model.json")


def test_calibrate_offline_needs_truth(kolakowski, tmp_path, capsys):
    rec = tmp_path / "robot"
    shutil.copytree(kolakowski / "robot", rec)
    (rec / "truth.csv").unlink()
    assert cli.main(["calibrate-offline", str(rec), "--out", str(tmp_path / "m.json")]) == 2
    assert "no truth.csv" in capsys.readouterr().err


def test_yu_phones_track_with_and_without_their_link(tmp_path, capsys):
    import_yu(FIXTURES / "yu2022", tmp_path)
    rec = tmp_path / "canteen-1"
    model = tmp_path / "model.json"
    assert cli.main(["calibrate-offline", str(rec), "--out", str(model)]) == 0
    fitted = load_model(model)
    assert set(fitted.tx_offsets) == {"m1", "m2"}
    # The fixture's few link readings span 13.3-13.5 m: too little to fit a link model, so none
    # is written, and --links refuses to run without one.
    assert "not written" in capsys.readouterr().out and fitted.mn_link is None
    assert cli.main(["track", str(rec), "--model", str(model), "--links"]) == 2
    assert "mn_link" in capsys.readouterr().err
    linked = tmp_path / "linked.json"
    data = json.loads(model.read_text())
    data["mn_link"] = {"A": -38.0, "n": 2.4, "sigma": 2.7}
    linked.write_text(json.dumps(data))
    outputs = {}
    for name, extra in (("plain", []), ("links", ["--links"])):
        path = tmp_path / f"{name}.json"
        assert cli.main(["track", str(rec), "--model", str(linked), "--json", str(path)]
                        + extra) == 0
        outputs[name] = json.loads(path.read_text())
    assert outputs["plain"]["links_fused"] == 0
    assert outputs["links"]["links_fused"] > 0
    assert set(outputs["links"]["formations"]) == {"phone1", "phone2"}
    assert outputs["links"]["mean_error_m"] != outputs["plain"]["mean_error_m"]
    assert "phone-to-phone links" in capsys.readouterr().out


# The suite's 300 s per test catches hangs; this one tunes on the whole calibration run: 94 s
# alone on a busy 2-core machine, over 300 s within a whole-suite run beside other work.
@pytest.mark.timeout(900)
def test_the_whole_kolakowski_run_with_settings_tuned_on_calibration_beats_the_baselines(
        tmp_path, full_dataset):
    """Issue 8's real-data acceptance: settings from `cofuse tune` on the calibration recording
    only; on the robot run the default report (horizontal: the truth has no real height) has a
    mean error <= 1.5 m and p90 <= 2.6 m, below both baselines."""
    data = full_dataset("kolakowski2021_ble_robot_CCBY4")
    import_kolakowski(data, tmp_path)
    model, tuned = str(tmp_path / "model.json"), str(tmp_path / "tuned.toml")
    assert cli.main(["calibrate-offline", str(tmp_path / "calibration"), "--out", model]) == 0
    assert cli.main(["tune", str(tmp_path / "calibration"), "--model", model,
                     "--out", tuned]) == 0
    assert cli.main(["track", str(tmp_path / "robot"), "--model", model, "--settings", tuned,
                     "--json", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["epochs"] == 719 and r["settings"]["error"] == "horizontal"
    assert r["mean_error_m"] <= 1.5 and r["p90_m"] <= 2.6
    assert r["mean_error_m"] < min(r["nls_mean_error_m"], r["centroid_mean_error_m"])
    assert r["p90_m"] < min(r["nls_p90_m"], r["centroid_p90_m"])
