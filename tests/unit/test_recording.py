"""The recording format: strict loading with file:line:column errors, the exact-float writer,
and the document's own example, which must load and track."""

from __future__ import annotations

import re
from pathlib import Path

import msgspec
import numpy as np
import pytest
from cofuse.services import cli
from cofuse.shared.messages import PathLossModelMsg, RssBatch, decode, encode
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.reader import Track, load_recording
from cofuse.shared.recording.site_file import parse_site
from cofuse.shared.recording.to_messages import inter_formation_links, rss_batches
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.site import format_site

DOC = Path(__file__).resolve().parents[2] / "docs" / "recording-format.md"

SITE = """
site = "t"
dim = 2

[[reference_nodes]]
name = "rn1"
position = [0.0, 0.0]

[[reference_nodes]]
name = "rn2"
position = [4.0, 0.0]

[[reference_nodes]]
name = "rn3"
position = [0.0, 3.0]

[[mobile_nodes]]
name = "a"

[[mobile_nodes]]
name = "b"

[[mobile_nodes]]
name = "c"

[[formations]]
name = "pair"
nodes = ["a", "b"]
body_offsets = [[0.0, 0.0], [0.0, -0.5]]

[[formations]]
name = "solo"
nodes = ["c"]
body_offsets = [[0.0, 0.0]]
"""

RSS = """t_ns,receiver,transmitter,rss_dbm
100,rn1,a,-50.0
100,rn2,a,-55.5
200,rn1,b,-51.0
300,rn3,c,-60.0
"""


def make(tmp_path: Path, rss: str = RSS, site: str = SITE, **extra: str) -> Path:
    folder = tmp_path / "rec"
    folder.mkdir(exist_ok=True)
    (folder / "site.toml").write_text(site)
    (folder / "rss.csv").write_text(rss)
    for name, text in extra.items():
        (folder / name.replace("_", ".", 1)).write_text(text)
    return folder


def where(exc: RecordingError) -> tuple[str, int | None, int | None]:
    return exc.file.name, exc.line, exc.column


def test_a_valid_recording_loads_in_time_order_with_names_resolved(tmp_path):
    rec = load_recording(make(tmp_path))
    assert rec.rss.t_ns.tolist() == [100, 100, 200, 300]
    names = [rec.site.node_names[i] for i in rec.rss.receiver]
    assert names == ["rn1", "rn2", "rn1", "rn3"]
    assert rec.rss.rss_dbm.tolist() == [-50.0, -55.5, -51.0, -60.0]
    assert rec.rss.beacon_seq is None
    assert rec.model is None and rec.truth == {} and rec.attitude == {}


@pytest.mark.parametrize("rss, expected, message", [
    ("t_ns,receiver,transmitter\n100,rn1,a\n", (1, 4), "missing column `rss_dbm`"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,-50\n100,rn9,a,-51\n", (3, 2),
     "'rn9' is not a reference or mobile node"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,-50\n100,rn2,a,abc\n", (3, 4),
     "'abc' is not a number"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,-50\n99,rn2,a,-51\n", (3, 1),
     "must not go backwards"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,NaN\n", (2, 4), "not a finite number"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,inf\n", (2, 4), "not a finite number"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,\n", (2, 4), "'' is not a number"),
    ("t_ns,receiver,transmitter,rss_dbm\n1.5e9,rn1,a,-50\n", (2, 1), "not a whole number"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,-130\n", (2, 4), "is not a reading"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,3\n", (2, 4), "is not a reading"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,rn1,a\n", (2, 4), "3 values for 4 columns"),
    ("t_ns,receiver,transmitter,rss_dbm,gain\n", (1, 5), "unknown column `gain`"),
    ("t_ns,receiver,receiver,rss_dbm\n", (1, 3), "appears twice"),
    ("t_ns,receiver,transmitter,rss_dbm\n100,a,a,-50\n", (2, 3), "cannot hear itself"),
    ("t_ns,receiver,transmitter,rss_dbm,beacon_seq\n100,rn1,a,-50,x\n", (2, 5),
     "not a non-negative whole number"),
])
def test_malformed_rss_stops_naming_file_line_and_column(tmp_path, rss, expected, message):
    with pytest.raises(RecordingError) as caught:
        load_recording(make(tmp_path, rss))
    assert where(caught.value) == ("rss.csv",) + expected
    assert message in str(caught.value)
    assert str(caught.value).startswith(f"{caught.value.file}:{expected[0]}:{expected[1]}: ")


@pytest.mark.parametrize("rss", [
    "t_ns,receiver,transmitter\n100,rn1,a\n",                          # missing column
    "t_ns,receiver,transmitter,rss_dbm\n100,rn7,a,-50\n",              # unknown anchor
    "t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,loud\n",             # non-numeric RSS
    "t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,-50\n50,rn1,a,-50\n",  # time backwards
    "t_ns,receiver,transmitter,rss_dbm\n100,rn1,a,nan\n",              # NaN
])
def test_the_cli_exits_2_with_the_location_on_malformed_recordings(tmp_path, capsys, rss):
    folder = make(tmp_path, rss, model_json=MODEL_JSON)
    assert cli.main(["track", str(folder)]) == 2
    err = capsys.readouterr().err
    assert re.search(r"rss\.csv:\d+:\d+: ", err), err
    assert cli.main(["calibrate-offline", str(folder), "--out", str(tmp_path / "m.json")]) == 2
    assert re.search(r"rss\.csv:\d+:\d+: ", capsys.readouterr().err)


MODEL_JSON = ('{"t_ns": 0, "kind": "log", "A": -40.0, "n": 2.0, "sigma": 3.0, "n_samples": 0, '
              '"residual_sigma": 3.0, "fitted_at_ns": 0}')


@pytest.mark.parametrize("name, text, expected, message", [
    ("attitude.csv", "t_ns,node,roll,pitch,yaw\n1,a,0,0,x\n", (2, 5), "'x' is not a number"),
    ("attitude.csv", "t_ns,node,roll,pitch,yaw\n1,rn1,0,0,0\n", (2, 2), "not a mobile node"),
    ("attitude.csv", "t_ns,node,roll,pitch\n", (1, 5), "missing column `yaw`"),
    ("truth.csv", "t_ns,target,x,y\n5,pair,1,2\n4,pair,1,2\n", (3, 1), "go backwards"),
    ("truth.csv", "t_ns,target,x,y\n5,ghost,1,2\n", (2, 2), "not a formation or mobile node"),
    ("truth.csv", "t_ns,target,x,y\n5,pair,nan,2\n", (2, 3), "not a finite number"),
    ("truth.csv", "t_ns,target,x,y,z\n5,pair,1,2,zz\n", (2, 5), "'zz' is not a number"),
])
def test_malformed_optional_tables_are_located_too(tmp_path, name, text, expected, message):
    folder = make(tmp_path)
    (folder / name).write_text(text)
    with pytest.raises(RecordingError) as caught:
        load_recording(folder)
    assert where(caught.value) == (name,) + expected
    assert message in str(caught.value)


@pytest.mark.parametrize("edit, message, line", [
    (lambda s: s.replace('position = [4.0, 0.0]', 'position = "far"'),
     "Expected `array`", 11),
    (lambda s: s + "\ncolour = 3\n", "unknown field `colour`", None),
    (lambda s: s.replace('position = [4.0, 0.0]', 'position = [4.0, 0.0, 1.0]'),
     "has 3 coordinates but `dim` is 2", None),
    (lambda s: s.replace('name = "c"', 'name = "a"', 1), "already used", None),
    (lambda s: s.replace('body_offsets = [[0.0, 0.0], [0.0, -0.5]]',
                         'body_offsets = [[0.1, 0.0], [0.0, -0.5]]'), "must be all zeros", None),
    (lambda s: s.replace('name = "rn1"', 'name = "rn1"\nheight = 2.0'), "give a height", None),
    (lambda s: s.replace("dim = 2", "dim = 2\noutline = [[0.0, 0.0], [1.0, 0.0]]"),
     "length >= 3", 4),
    (lambda s: s.replace("dim = 2", "dim = 2 2"), "not valid TOML", 3),
])
def test_site_errors_name_the_file_and_the_key(tmp_path, edit, message, line):
    with pytest.raises(RecordingError) as caught:
        load_recording(make(tmp_path, site=edit(SITE)))
    assert caught.value.file.name == "site.toml"
    assert message in str(caught.value)
    if line is not None:
        assert caught.value.line == line


def test_model_names_are_checked_against_the_site(tmp_path):
    bad = MODEL_JSON[:-1] + ', "rx_offsets": {"rn1": 1.0, "ap7": 2.0}}'
    with pytest.raises(RecordingError, match="'ap7', which is not a reference node"):
        load_recording(make(tmp_path, model_json=bad))
    (tmp_path / "rec" / "model.json").unlink()
    updates = MODEL_JSON + "\n" + MODEL_JSON.replace('"t_ns": 0', '"t_ns": -5') + "\n"
    with pytest.raises(RecordingError) as caught:
        load_recording(make(tmp_path, **{"model-updates.jsonl": updates}))
    assert caught.value.line == 2


def test_the_writer_round_trips_floats_bit_for_bit(tmp_path):
    site = parse_site(SITE)
    rng = np.random.default_rng(7)
    rss = -120.0 + 119.999 * rng.random(200)
    angles = rng.normal(0.0, 2.0, (50, 3))
    truth = rng.normal(0.0, 1e3, (50, 2))
    with RecordingWriter(tmp_path / "w", site, beacon_seq=True) as rec:
        for k, value in enumerate(rss):
            rec.write_rss(1000 + k, "rn2", "b", value, beacon_seq=k)
        for k, (a, p) in enumerate(zip(angles, truth)):
            rec.write_attitude(1000 + k, "b", *a)
            rec.write_truth(1000 + k, "pair", p)
    loaded = load_recording(tmp_path / "w")
    assert loaded.rss.rss_dbm.tobytes() == rss.tobytes()
    assert loaded.rss.beacon_seq.tolist() == list(range(200))
    assert loaded.attitude["b"].values.tobytes() == angles.tobytes()
    assert loaded.truth["pair"].values.tobytes() == truth.tobytes()
    assert parse_site(format_site(site)) == site


def test_the_writer_reorders_within_its_window_and_counts_later_rows(tmp_path):
    site = parse_site(SITE)
    with RecordingWriter(tmp_path / "w", site, reorder_window_ns=10) as rec:
        for t in (100, 95, 105, 96, 120, 99):   # 99 arrives once 105 (<= 120 - 10) is written
            rec.write_rss(t, "rn1", "a", -50.0)
    assert rec.late_rows == 1
    assert load_recording(tmp_path / "w").rss.t_ns.tolist() == [95, 96, 100, 105, 120]
    with RecordingWriter(tmp_path / "strict", site) as rec:
        rec.write_rss(10, "rn1", "a", -50.0)
        with pytest.raises(ValueError, match="before the previous row"):
            rec.write_rss(9, "rn1", "a", -50.0)


def test_the_writer_refuses_what_the_loader_would_refuse(tmp_path):
    with RecordingWriter(tmp_path / "w", parse_site(SITE)) as rec:
        for bad in [("rn1", "a", float("nan")), ("rn1", "a", 1.0), ("rn1", "zz", -50.0),
                    ("a", "a", -50.0)]:
            with pytest.raises(ValueError):
                rec.write_rss(1, *bad)
        with pytest.raises(ValueError):
            rec.write_truth(1, "pair", [1.0, 2.0, 3.0])


def test_rss_batches_group_readings_per_node_and_count_rounds_without_beacon_seq(tmp_path):
    rss = ("t_ns,receiver,transmitter,rss_dbm\n"
           "100,rn1,a,-50\n100,rn2,a,-51\n100,b,a,-40\n"   # a's beacon: 2 RNs and peer b
           "110,rn1,b,-52\n"                              # b's beacon: same round as a's
           "200,a,rn3,-53\n"                              # a hears rn3: a new round (a again)
           "200,c,b,-70\n")                               # between formations: a link
    rec = load_recording(make(tmp_path, rss))
    batches = list(rss_batches(rec))
    assert [(b.t_ns, b.formation, b.node, b.beacon_seq) for b in batches] == [
        (100, "pair", "a", 0), (110, "pair", "b", 0), (200, "pair", "a", 1)]
    assert batches[0].rn == ["rn1", "rn2"] and batches[0].rss_dbm == [-50.0, -51.0]
    assert batches[0].peer == ["b"] and batches[0].peer_rss_dbm == [-40.0]
    assert batches[2].rn == ["rn3"]
    assert [(link.node_a, link.node_b, link.rss_dbm) for link in inter_formation_links(rec)] \
        == [("c", "b", -70.0)]


def test_rss_batches_keep_recorded_beacon_seq(tmp_path):
    rss = "t_ns,receiver,transmitter,rss_dbm,beacon_seq\n5,rn1,a,-50,65535\n6,rn1,b,-50,65535\n"
    batches = list(rss_batches(load_recording(make(tmp_path, rss))))
    assert [b.beacon_seq for b in batches] == [65535, 65535]
    assert all(decode(RssBatch, encode(b)) == b for b in batches)


def test_truth_is_interpolated_inside_its_gaps_only():
    track = Track(np.array([0, 10, 100]), np.array([[0.0, 0.0], [10.0, 20.0], [10.0, 20.0]]))
    out = track.at(np.array([-1, 0, 5, 10, 50, 100, 101]), max_gap_ns=20)
    assert np.isnan(out[0]).all() and np.isnan(out[6]).all()
    assert out[1].tolist() == [0.0, 0.0] and out[2].tolist() == [5.0, 10.0]
    assert out[3].tolist() == [10.0, 20.0] and out[5].tolist() == [10.0, 20.0]
    assert np.isnan(out[4]).all()                       # 10 -> 100 is wider than 20 ns


def test_model_json_is_a_path_loss_model_message():
    from cofuse.shared.recording.model_file import (
        ModelFile,
        format_model,
        model_file_from_message,
        parse_model,
    )
    msg = PathLossModelMsg(t_ns=5, kind="log", A=-41.25, n=2.125, sigma=3.5, n_samples=9,
                           residual_sigma=3.5, fitted_at_ns=5, rx_offsets={"rn1": 0.1})
    text = format_model(model_file_from_message(msg))
    assert msgspec.json.decode(text, type=PathLossModelMsg) == msg
    assert isinstance(parse_model(text), ModelFile)
    with pytest.raises(RecordingError, match="sigma"):
        parse_model(text.replace('"sigma":3.5', '"sigma":-1.0'))


def _doc_blocks() -> dict[str, str]:
    """The example recording of docs/recording-format.md: the fenced block after each
    "`name`:" line of its last section."""
    text = DOC.read_text(encoding="utf-8")
    example = text[text.index("## A complete example"):]
    blocks = re.findall(r"^`([\w.]+)`[^\n]*:\n\n```\w*\n(.*?)^```", example, re.S | re.M)
    return dict(blocks)


def test_the_documented_example_builds_a_recording_that_tracks(tmp_path, capsys):
    blocks = _doc_blocks()
    assert set(blocks) == {"site.toml", "rss.csv", "truth.csv", "model.json"}
    folder = tmp_path / "cart"
    folder.mkdir()
    for name, body in blocks.items():
        (folder / name).write_text(body)
    rec = load_recording(folder)
    assert len(rec.rss) == 16 and rec.model is not None
    report = tmp_path / "report.json"
    assert cli.main(["track", str(folder), "--json", str(report)]) == 0
    result = msgspec.json.decode(report.read_bytes())
    assert result["epochs"] == 4
    # Noise-free readings of the documented model: the fixes land on the truth.
    assert result["nls_mean_error_m"] < 1e-3
    assert result["mean_error_m"] < 1.0
    assert "cart" in capsys.readouterr().out
