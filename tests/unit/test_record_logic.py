"""Record and replay without a network: the recorder's writing rules, the replay stream built
from a recording, --loop shifting, the site conversions, and the promise both rest on — the
fuser fed the replayed messages gives bit for bit what `cofuse track` gives on the recording."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from cofuse.services import cli
from cofuse.services.fuse.fusion import Fuser
from cofuse.services.record.recorder import (
    ATTITUDE,
    CALIBRATION,
    ESTIMATE,
    ESTIMATE_COLUMNS,
    MODEL,
    RSS,
    TRUTH,
    EstimateLog,
    Recorder,
)
from cofuse.services.record.sites import check_compatible, recording_site
from cofuse.services.replay import stream as replay
from cofuse.services.replay.cli import _speed
from cofuse.services.track.offline import OfflineConfig, track_recording
from cofuse.shared import keys
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import (
    AttitudeSample,
    CalibrationSamples,
    Estimate,
    GroundTruth,
    PathLossModelMsg,
    RssBatch,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.recording.site_file import parse_site
from cofuse.shared.recording.to_messages import rss_batches
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.service import Counters
from cofuse.shared.site import Gateway, Site, load_site
from cofuse.shared.tracking.rounds import seq_newer
from cofuse.shared.tracking.settings import TrackingSettings

REPO = Path(__file__).resolve().parents[2]
SITE_FILE = REPO / "configs" / "site.toml"
LIVE = load_site(SITE_FILE)
SITE = recording_site(LIVE, source="unit test")
T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000
CARTS = {"cart1": (3.0, 0.0), "cart2": (2.0, math.pi)}  # lane y and heading of each cart


def model(t_ns: int, fitted_at_ns: int, A: float = PAPER_LOG.A, **offsets) -> PathLossModelMsg:
    return PathLossModelMsg(t_ns=t_ns, kind="log", A=A, n=PAPER_LOG.n, sigma=PAPER_LOG.sigma,
                            n_samples=100, residual_sigma=3.0, fitted_at_ns=fitted_at_ns,
                            **offsets)


def live_traffic(rounds: int = 40, seed: int = 3) -> list[tuple[str, msgspec.Struct]]:
    """What a recorder hears from a simulated run, in arrival order: two carts walking along
    the corridor, their buddies' and the RNs' readings (some missed), attitude, truth, an RN
    calibration report every second, and a model refit half-way."""
    rng = np.random.default_rng(seed)
    rn_positions = np.array([rn.position for rn in LIVE.reference_nodes])
    rn_names = [rn.name for rn in LIVE.reference_nodes]
    traffic: list[tuple[str, msgspec.Struct]] = []
    for k in range(rounds):
        t = T0 + k * PERIOD
        if k == rounds // 2:
            traffic.append((MODEL, model(t - 1_000_000, T0 + 5, A=-38.5)))
        for f, (name, (lane, yaw)) in enumerate(CARTS.items()):
            formation = LIVE.formation_by_name[name]
            host = np.array([2.0 + 0.05 * k, lane])
            rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
            nodes = host + np.array(formation.body_offsets) @ rotation.T
            for node in formation.nodes:
                traffic.append((ATTITUDE, AttitudeSample(t_ns=t - 3_000_000, formation=name,
                                                         node=node, roll=0.0, pitch=0.0,
                                                         yaw=yaw + rng.normal(0, 0.01))))
            for i, node in enumerate(formation.nodes):
                d = np.linalg.norm(rn_positions - nodes[i], axis=1)
                rss = PAPER_LOG.mean_rss(d) + rng.normal(0, PAPER_LOG.sigma, len(d))
                heard = (rng.random(len(d)) > 0.1) & (rss > -95)
                buddy = formation.nodes[1 - i]
                # Frames often arrive in one serial read, so with the same t_ns.
                t_batch = t + (0 if k % 3 else (2 * f + i) * 1_000)
                traffic.append((RSS, RssBatch(
                    t_ns=t_batch, gateway="gw0", formation=name, node=node, beacon_seq=k % 65536,
                    rn=[n for n, h in zip(rn_names, heard) if h],
                    rss_dbm=[float(v) for v, h in zip(rss, heard) if h],
                    peer=[buddy], peer_rss_dbm=[float(rng.normal(-30, 2))])))
            traffic.append((TRUTH, GroundTruth(
                t_ns=t, formation=name, position=host.tolist(), velocity=[0.5, 0.0],
                node=list(formation.nodes), node_position=nodes.tolist(), roll=0.0, pitch=0.0,
                yaw=yaw)))
        if k % 10 == 5:
            traffic.append((CALIBRATION, CalibrationSamples(
                t_ns=t + 2_000_000, gateway="gw0", beacon_seq=k, tx=["rn01", "rn01"],
                rx=["rn02", "rn03"], distance_m=[5.0, 8.0], rss_dbm=[-51.25, -55.5])))
    return traffic


def record(folder: Path, traffic, initial_model: PathLossModelMsg | None = None,
           estimates: bool = False, clock=None) -> Counters:
    counters = Counters()
    folder.mkdir(parents=True, exist_ok=True)
    log = EstimateLog(folder / "estimates.csv") if estimates else None
    with RecordingWriter(folder, SITE, beacon_seq=True, reorder_window_ns=PERIOD) as writer:
        recorder = Recorder(writer, counters, log, clock=clock)
        if initial_model is not None:
            recorder.take(MODEL, encode(initial_model))
        for kind, message in traffic:
            recorder.take(kind, encode(message))
    if log is not None:
        log.close()
    return counters


def readings(rounds: int) -> list[tuple[str, msgspec.Struct]]:
    """live_traffic without its model refit."""
    return [(kind, m) for kind, m in live_traffic(rounds) if kind != MODEL]


@pytest.fixture
def recorded(tmp_path):
    traffic = live_traffic()
    folder = tmp_path / "rec"
    counters = record(folder, traffic, initial_model=model(T0 - 10**9, T0))
    return traffic, folder, counters


# ---------------------------------------------------------------------------------------------
# The recorder


def test_recorded_batches_reassemble_exactly(recorded):
    traffic, folder, counters = recorded
    sent = [m for kind, m in traffic if kind == RSS]
    rec = load_recording(folder)
    assert [msgspec.structs.replace(b, gateway="gw0") for b in rss_batches(rec)] == sent
    assert counters["rss_batches"] == len(sent)
    assert counters["rss_rows"] == sum(len(b.rn) + len(b.peer) for b in sent) + 4 * 2


def test_attitude_truth_and_site_round_trip(recorded):
    traffic, folder, _ = recorded
    rec = load_recording(folder)
    assert rec.site == SITE
    attitude = [m for kind, m in traffic if kind == ATTITUDE and m.node == "mn2b"]
    assert rec.attitude["mn2b"].t_ns.tolist() == [m.t_ns for m in attitude]
    assert rec.attitude["mn2b"].values[:, 2].tolist() == [m.yaw for m in attitude]
    truth = [m for kind, m in traffic if kind == TRUTH and m.formation == "cart2"]
    assert rec.truth["cart2"].values.tolist() == [m.position for m in truth]
    assert rec.truth["mn2b"].values.tolist() == [m.node_position[1] for m in truth]
    assert "mn2a" not in rec.truth  # the host's truth is its formation's


def test_model_before_readings_is_model_json_and_refits_are_updates(recorded):
    traffic, folder, counters = recorded
    rec = load_recording(folder)
    assert rec.model.fitted_at_ns == T0
    refit = next(m for kind, m in traffic if kind == MODEL)
    assert [m.A for m in rec.model_updates] == [refit.A]
    assert rec.model_updates[0].t_ns == refit.t_ns
    assert counters["models"] == 2


def test_a_model_not_newer_than_the_current_one_is_not_written_again(tmp_path):
    first = model(T0, T0)
    traffic = [(MODEL, model(T0 + 7, T0)), (MODEL, model(T0 + 8, T0 - 1))]
    traffic += readings(rounds=2)
    counters = record(tmp_path / "rec", traffic, initial_model=first)
    rec = load_recording(tmp_path / "rec")
    assert rec.model.t_ns == T0 and rec.model_updates == ()
    assert counters["models_not_newer"] == 2


def test_a_fit_valid_from_a_later_round_is_an_update_even_before_the_first_reading(tmp_path):
    fresh = model(T0 - 5, T0 - 5)
    fresh = msgspec.structs.replace(fresh, valid_from_ns=T0 + 3 * PERIOD)
    record(tmp_path / "rec", readings(rounds=5), initial_model=fresh)
    rec = load_recording(tmp_path / "rec")
    assert rec.model is None
    assert [m.valid_from_ns for m in rec.model_updates] == [T0 + 3 * PERIOD]
    assert '"valid_from_ns":' in (tmp_path / "rec" / "model-updates.jsonl").read_text()


YEAR_NS = 365 * 24 * 3600 * 10**9


def test_times_far_from_this_hosts_clock_are_dropped_and_spoil_nothing(tmp_path):
    """Issue 9: a model "fitted" 100 years ahead made every genuine refit after it
    `models_not_newer`, and a row stamped ten years ahead went into the recording (a replay
    waits ten years for it) and ended its table's reordering (every later row out of order was
    `late_rows`). Checked against this host's clock (here: the end of the
    traffic), they are dropped and counted, and the recording is the genuine traffic's."""
    genuine = live_traffic()
    first_rss = next(m for kind, m in genuine if kind == RSS)
    first_attitude = next(m for kind, m in genuine if kind == ATTITUDE)
    first_truth = next(m for kind, m in genuine if kind == TRUTH)
    ahead = 10 * YEAR_NS
    forged = [(MODEL, model(T0 + PERIOD, T0 + 100 * YEAR_NS, A=-20.0)),
              (RSS, msgspec.structs.replace(first_rss, t_ns=first_rss.t_ns + ahead,
                                            beacon_seq=1)),
              (RSS, msgspec.structs.replace(first_rss, rss_t_ns=[T0 + ahead] * len(first_rss.rn))),
              (ATTITUDE, msgspec.structs.replace(first_attitude, t_ns=T0 + ahead)),
              (TRUTH, msgspec.structs.replace(first_truth, t_ns=T0 - 2 * YEAR_NS))]
    traffic = genuine[:3] + forged + genuine[3:]
    initial = model(T0 - 10**9, T0)
    now = T0 + 40 * PERIOD

    counters = record(tmp_path / "checked", traffic, initial_model=initial, clock=lambda: now)
    record(tmp_path / "genuine", genuine, initial_model=initial, clock=lambda: now)
    checked, clean = load_recording(tmp_path / "checked"), load_recording(tmp_path / "genuine")
    assert list(rss_batches(checked)) == list(rss_batches(clean))
    assert {n: a.t_ns.tolist() for n, a in checked.attitude.items()} == \
        {n: a.t_ns.tolist() for n, a in clean.attitude.items()}
    assert {n: t.t_ns.tolist() for n, t in checked.truth.items()} == \
        {n: t.t_ns.tolist() for n, t in clean.truth.items()}
    assert [m.A for m in checked.model_updates] == [-38.5]
    assert (counters["implausible_model"], counters["ahead_of_clock"],
            counters["behind_clock"]) == (1, 3, 1)
    assert counters["late_rows"] == 0 and counters["models_not_newer"] == 0

    # Without the check (--no-clock-check), the forged times take the recording over.
    unchecked = record(tmp_path / "unchecked", traffic, initial_model=initial)
    assert [m.A for m in load_recording(tmp_path / "unchecked").model_updates] == [-20.0]
    assert unchecked["models_not_newer"] == 1
    assert load_recording(tmp_path / "unchecked").rss.t_ns.max() >= T0 + ahead


def test_receive_offsets_of_mobile_nodes_are_not_recorded(tmp_path):
    fitted = model(T0, T0, rx_offsets={"rn01": 1.5, "mn1b": -0.5}, tx_offsets={"mn1a": 0.25})
    counters = record(tmp_path / "rec", readings(rounds=1), initial_model=fitted)
    rec = load_recording(tmp_path / "rec")
    assert rec.model.rx_offsets == {"rn01": 1.5} and rec.model.tx_offsets == {"mn1a": 0.25}
    assert counters["model_offsets_not_recorded"] == 1


def test_an_update_overtaken_by_an_older_one_keeps_the_file_in_time_order(tmp_path):
    traffic = readings(rounds=1)
    traffic += [(MODEL, model(T0 + 50, T0 + 2)), (MODEL, model(T0 + 40, T0 + 3))]
    record(tmp_path / "rec", traffic, initial_model=model(T0, T0))
    updates = load_recording(tmp_path / "rec").model_updates
    assert [(m.t_ns, m.fitted_at_ns) for m in updates] == [(T0 + 50, T0 + 2), (T0 + 50, T0 + 3)]


def test_bad_messages_are_dropped_whole_and_counted(tmp_path):
    good = RssBatch(t_ns=T0, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=1,
                    rn=["rn01"], rss_dbm=[-50.0])
    traffic = [
        (RSS, msgspec.structs.replace(good, rn=["rn01", "rn99"], rss_dbm=[-50.0, -60.0])),
        (RSS, msgspec.structs.replace(good, formation="cart2")),
        (RSS, msgspec.structs.replace(good, rn=["rn01", "rn02"], rss_dbm=[-50.0, 3.0])),
        (RSS, msgspec.structs.replace(good, peer=["mn2a"], peer_rss_dbm=[-40.0])),
        (ATTITUDE, AttitudeSample(t_ns=T0, formation="cart1", node="mn9", roll=0.0, pitch=0.0,
                                  yaw=0.0)),
        (TRUTH, GroundTruth(t_ns=T0, formation="cart1", position=[1.0, 2.0, 3.0],
                            velocity=[0.0, 0.0, 0.0], node=[], node_position=[], roll=0.0,
                            pitch=0.0, yaw=0.0)),
        (CALIBRATION, CalibrationSamples(t_ns=T0, gateway="gw0", beacon_seq=1, tx=["mn1a"],
                                         rx=["rn01"], distance_m=[1.0], rss_dbm=[-40.0])),
        (RSS, good),
    ]
    counters = Counters()
    folder = tmp_path / "rec"
    with RecordingWriter(folder, SITE, beacon_seq=True) as writer:
        recorder = Recorder(writer, counters)
        for kind, message in traffic:
            recorder.take(kind, encode(message))
        recorder.take(RSS, b"\x93not a batch")
    rec = load_recording(folder)
    assert list(rss_batches(rec, "gw0")) == [good]
    assert counters["unknown_name"] == 5
    assert counters["out_of_range_rss"] == 1
    assert counters["wrong_dimension"] == 1
    assert counters["malformed"] == 1
    assert rec.attitude == {} and rec.truth == {}


def test_rows_later_than_the_reorder_window_are_counted(tmp_path):
    batch = RssBatch(t_ns=T0, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=1,
                     rn=["rn01"], rss_dbm=[-50.0])
    counters = Counters()
    with RecordingWriter(tmp_path / "rec", SITE, beacon_seq=True,
                         reorder_window_ns=1000) as writer:
        recorder = Recorder(writer, counters)
        recorder.take(RSS, encode(batch))
        recorder.take(RSS, encode(msgspec.structs.replace(batch, t_ns=T0 + 500, beacon_seq=2)))
        recorder.take(RSS, encode(msgspec.structs.replace(batch, t_ns=T0 + 5000, beacon_seq=3)))
        recorder.take(RSS, encode(msgspec.structs.replace(batch, t_ns=T0 + 100, beacon_seq=4)))
    rec = load_recording(tmp_path / "rec")
    assert rec.rss.beacon_seq.tolist() == [1, 2, 3]
    assert counters["late_rows"] == 1


def test_estimates_csv_keeps_the_live_estimates_exactly(tmp_path):
    estimate = Estimate(t_ns=T0, formation="cart1", position=[0.1 + 0.2, 1 / 3],
                        velocity=[0.5, -1e-17], covariance=[4.0, 0, 0, 0, 0, 2.25, 0, 0,
                                                            0, 0, 1, 0, 0, 0, 0, 1],
                        covariance_dim=4, node=["mn1a", "mn1b"],
                        node_position=[[0.3, 0.3], [0.3, -0.2]], readings_used=12,
                        readings_rejected=1, attitude_age_ns=3_000_000)
    stranger = msgspec.structs.replace(estimate, formation="cart9")
    counters = record(tmp_path / "rec", [(ESTIMATE, estimate), (ESTIMATE, stranger)],
                      estimates=True)
    with (tmp_path / "rec" / "estimates.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(ESTIMATE_COLUMNS) and len(rows) == 1
    row = rows[0]
    assert (float(row["x"]), float(row["y"])) == (0.1 + 0.2, 1 / 3)
    assert float(row["vy"]) == -1e-17 and row["z"] == "" and row["std_z"] == ""
    assert (float(row["std_x"]), float(row["std_y"])) == (2.0, 1.5)
    assert (row["readings_used"], row["attitude_age_ns"], row["attitude_stale"]) == (
        "12", "3000000", "0")
    assert counters["unknown_name"] == 1


# ---------------------------------------------------------------------------------------------
# The replay stream


def test_replay_publishes_the_recorded_messages_on_the_live_keys(recorded):
    traffic, folder, _ = recorded
    stream = replay.build_stream(load_recording(folder), "site-b", "gwr")
    by_kind = {}
    for event in stream.events:
        by_kind.setdefault(event.kind, []).append(event)
    sent = [msgspec.structs.replace(m, gateway="gwr") for kind, m in traffic if kind == RSS]
    assert [e.message for e in by_kind[replay.RSS]] == sent
    assert {e.key for e in by_kind[replay.RSS]} == {keys.rss("site-b", f, "gwr") for f in CARTS}
    attitude = sorted((m for kind, m in traffic if kind == ATTITUDE),
                      key=lambda m: (m.t_ns, m.node))
    assert sorted((e.message for e in by_kind[replay.ATTITUDE]),
                  key=lambda m: (m.t_ns, m.node)) == attitude
    assert by_kind[replay.ATTITUDE][0].key == keys.attitude("site-b", "cart1", "mn1a")
    calibration = [msgspec.structs.replace(m, gateway="gwr")
                   for kind, m in traffic if kind == CALIBRATION]
    assert [e.message for e in by_kind[replay.CALIBRATION]] == calibration
    assert stream.initial_model.fitted_at_ns == T0
    assert [e.message.A for e in by_kind[replay.MODEL]] == [-38.5]
    assert stream.skipped == {}


def test_replay_order_is_time_then_attitude_model_readings_truth(recorded):
    _, folder, _ = recorded
    events = replay.build_stream(load_recording(folder), SITE.site, "gw0").events
    order = [(e.t_ns, replay.RANK[e.kind]) for e in events]
    assert order == sorted(order)
    assert replay.RANK[replay.ATTITUDE] < replay.RANK[replay.MODEL] < replay.RANK[replay.RSS] \
        < replay.RANK[replay.TRUTH]


def test_replayed_truth_carries_node_positions_velocity_and_attitude(recorded):
    traffic, folder, _ = recorded
    stream = replay.build_stream(load_recording(folder), SITE.site, "gw0")
    truth = [e.message for e in stream.events if e.kind == replay.TRUTH
             and e.message.formation == "cart2"]
    sent = [m for kind, m in traffic if kind == TRUTH and m.formation == "cart2"]
    assert [(m.t_ns, m.position, m.node, m.node_position) for m in truth] == [
        (m.t_ns, m.position, m.node, m.node_position) for m in sent]
    assert truth[5].velocity == pytest.approx([0.5, 0.0])
    assert truth[5].yaw == pytest.approx(math.pi, abs=0.05)  # the IMU's, nearest in time


def test_replay_serves_an_imported_recording(tmp_path):
    """As `cofuse import` writes them: no beacon_seq, the anchor as transmitter, truth of a
    node, readings between formations."""
    site = parse_site("""
site = "flat"
dim = 2
[[reference_nodes]]
name = "a1"
position = [0.0, 0.0]
[[reference_nodes]]
name = "a2"
position = [4.0, 0.0]
[[mobile_nodes]]
name = "phone1"
[[mobile_nodes]]
name = "phone2"
[[formations]]
name = "p1"
nodes = ["phone1"]
body_offsets = [[0.0, 0.0]]
[[formations]]
name = "p2"
nodes = ["phone2"]
body_offsets = [[0.0, 0.0]]
""")
    with RecordingWriter(tmp_path / "rec", site) as writer:
        for k in range(3):
            t = T0 + k * 10**9
            writer.write_rss(t, "phone1", "a1", -50.0 - k)
            writer.write_rss(t, "phone1", "a2", -60.0)
            writer.write_rss(t, "phone2", "a1", -55.0)
            writer.write_rss(t + 1, "phone1", "phone2", -70.0)
            writer.write_attitude(t, "phone1", 0.0, 0.0, 1.0)
            writer.write_truth(t, "phone1", [1.0 + k, 2.0])
    stream = replay.build_stream(load_recording(tmp_path / "rec"), "flat", "replay")
    batches = [e.message for e in stream.events if e.kind == replay.RSS]
    assert [(b.node, b.beacon_seq, b.rn, b.rss_dbm) for b in batches[:2]] == [
        ("phone1", 0, ["a1", "a2"], [-50.0, -60.0]), ("phone2", 0, ["a1"], [-55.0])]
    assert [b.beacon_seq for b in batches if b.node == "phone1"] == [0, 1, 2]
    truth = [e.message for e in stream.events if e.kind == replay.TRUTH]
    assert [(m.formation, m.position, m.velocity) for m in truth] == [
        ("p1", [1.0, 2.0], [1.0, 0.0]), ("p1", [2.0, 2.0], [1.0, 0.0]),
        ("p1", [3.0, 2.0], [1.0, 0.0])]
    assert truth[0].yaw == 1.0
    assert stream.initial_model is None
    assert stream.skipped == {"links_between_formations": 3}


def test_without_models_none_is_published(recorded):
    _, folder, _ = recorded
    stream = replay.build_stream(load_recording(folder), SITE.site, "gw0", models=False)
    assert stream.initial_model is None
    assert stream.count(replay.MODEL) == 0


def test_each_lap_of_a_loop_is_news_to_a_fuser(recorded):
    _, folder, _ = recorded
    stream = replay.build_stream(load_recording(folder), SITE.site, "gw0")
    plan = replay.LoopPlan.of(stream)
    assert plan.lap_ns == stream.t_last - stream.t_first + replay.LOOP_GAP_NS
    assert plan.shift(stream.events[0], 0) is stream.events[0]
    for formation in CARTS:
        batches = [e for e in stream.events if e.kind == replay.RSS
                   and e.message.formation == formation]
        last_of_lap_0 = batches[-1].message
        first_of_lap_1 = plan.shift(batches[0], 1).message
        assert seq_newer(first_of_lap_1.beacon_seq, last_of_lap_0.beacon_seq)
        assert first_of_lap_1.beacon_seq == (last_of_lap_0.beacon_seq + 1) % 65536
        assert first_of_lap_1.t_ns - last_of_lap_0.t_ns >= replay.LOOP_GAP_NS
    models = [stream.initial_model] + [e.message for e in stream.events if e.kind == replay.MODEL]
    lap_1 = plan.shift_message(stream.initial_model, replay.MODEL, 1)
    assert lap_1.fitted_at_ns > max(m.fitted_at_ns for m in models)
    # model.json applies from the first message of each lap on.
    assert stream.initial_model.valid_from_ns == stream.t_first
    assert lap_1.valid_from_ns == stream.t_first + plan.lap_ns


def test_speed_option():
    assert _speed("max") == math.inf and _speed("0") == math.inf and _speed("2.5") == 2.5
    with pytest.raises(Exception):
        _speed("-1")


# ---------------------------------------------------------------------------------------------
# The promise: replay into the fuser == cofuse track on the recording


def test_fuser_fed_the_replay_matches_offline_tracking_bit_for_bit(recorded):
    _, folder, _ = recorded
    rec = load_recording(folder)
    stream = replay.build_stream(rec, LIVE.site, "gw0")
    formations = [LIVE.formation_by_name[name] for name in CARTS]
    fuser = Fuser(LIVE, formations, TrackingSettings(), stream.initial_model, Counters())
    live = []
    for event in stream.events:
        if event.kind == replay.RSS:
            live += fuser.rss(encode(event.message), now=0.0)
        elif event.kind == replay.ATTITUDE:
            live += fuser.attitude_sample(encode(event.message), now=0.0)
        elif event.kind == replay.MODEL:
            fuser.add_model(event.message)
    live += fuser.flush()

    offline = track_recording(rec, rec.model, rec.model_updates,
                              OfflineConfig(TrackingSettings(), False))
    tracked = [(e.formation, e.t_ns, e.position.tolist())
               for run in offline.formations.values() for e in run.estimates if e is not None]
    assert len(tracked) == len(live) > 70
    assert sorted(tracked) == sorted((e.formation, e.t_ns, e.position) for e in live)


def _schedule_traffic() -> list[tuple[str, msgspec.Struct]]:
    """live_traffic of a run whose calibration service fits its first model during the run:
    fitted at round 10, valid from round 15; a refit at round 25, valid from round 30."""
    traffic = readings(rounds=40)
    first = msgspec.structs.replace(model(T0 + 10 * PERIOD, T0 + 10 * PERIOD, A=-41.0),
                                    valid_from_ns=T0 + 15 * PERIOD)
    refit = msgspec.structs.replace(model(T0 + 25 * PERIOD, T0 + 25 * PERIOD, A=-38.0),
                                    valid_from_ns=T0 + 30 * PERIOD)
    for fit in (first, refit):
        at = next(k for k, (kind, m) in enumerate(traffic) if kind == RSS and m.t_ns > fit.t_ns)
        traffic.insert(at, (MODEL, fit))
    return traffic


def _live_fuser(traffic, delay_models_by: int = 0) -> list[Estimate]:
    """What a fuser started with the pipeline publishes: batches before its first model are
    dropped, then everything is fused in arrival order; each model reaches it
    `delay_models_by` messages late."""
    fuser = None
    pending: list[tuple[int, PathLossModelMsg]] = []
    out = []
    for k, (kind, message) in enumerate(traffic):
        if kind == MODEL:
            pending.append((k + delay_models_by, message))
        for due, fit in [p for p in pending if p[0] <= k]:
            pending.remove((due, fit))
            if fuser is None:
                fuser = Fuser(LIVE, [LIVE.formation_by_name[n] for n in CARTS], TrackingSettings(),
                              fit, Counters())
            else:
                fuser.add_model(fit)
        if fuser is None:
            continue
        if kind == RSS:
            out += fuser.rss(encode(message), now=0.0)
        elif kind == ATTITUDE:
            out += fuser.attitude_sample(encode(message), now=0.0)
    return out + fuser.flush()


def test_without_model_json_track_starts_where_the_live_fuser_did_and_switches_with_it(tmp_path):
    traffic = _schedule_traffic()
    record(tmp_path / "rec", traffic)
    rec = load_recording(tmp_path / "rec")
    assert rec.model is None and len(rec.model_updates) == 2
    offline = track_recording(rec, None, rec.model_updates, OfflineConfig(TrackingSettings(), False))
    tracked = sorted((e.formation, e.t_ns, e.position.tolist())
                     for run in offline.formations.values() for e in run.estimates if e)
    assert min(t for _, t, _ in tracked) >= T0 + 15 * PERIOD
    assert sum(run.before_model for run in offline.formations.values()) == 2 * 15
    live = _live_fuser(traffic)
    assert sorted((e.formation, e.t_ns, e.position) for e in live) == tracked
    # The models reaching the fuser later (but before they apply) change nothing.
    assert sorted((e.formation, e.t_ns, e.position) for e in _live_fuser(traffic, 25)) == tracked


def test_track_cli_reports_the_rounds_before_the_first_model(tmp_path, capsys):

    record(tmp_path / "rec", _schedule_traffic())
    assert cli.main(["track", str(tmp_path / "rec"), "--out", str(tmp_path / "e.csv")]) == 0
    printed = capsys.readouterr().out
    assert "model-updates.jsonl" in printed
    assert "30 epochs before the first model came into force were not tracked" in printed
    with (tmp_path / "e.csv").open() as f:
        assert min(int(row["t_ns"]) for row in csv.DictReader(f)) >= T0 + 15 * PERIOD


# ---------------------------------------------------------------------------------------------
# Sites


def test_recording_site_is_the_live_site():
    assert SITE.rn_names == tuple(rn.name for rn in LIVE.reference_nodes)
    assert [rn.address for rn in SITE.reference_nodes] == [rn.address
                                                           for rn in LIVE.reference_nodes]
    assert SITE.formation_by_name["cart2"].body_offsets == [[0.0, 0.0], [0.0, -0.5]]
    check_compatible(SITE, LIVE, SITE_FILE)


@pytest.mark.parametrize("change, key", [
    (("position = [8.0, 0.0]", "position = [8.0, 0.5]"), "$.reference_nodes[2].position"),
    (('nodes = ["mn1a", "mn1b"]', 'nodes = ["mn1b", "mn1a"]'), "$.formations[0].nodes"),
    (("body_offsets = [[0.0, 0.0], [0.0, -0.5]]\n\n[[formations]]\nname = \"cart2\"",
      "body_offsets = [[0.0, 0.0], [0.0, 0.5]]\n\n[[formations]]\nname = \"cart2\""),
     "$.formations[0].body_offsets[1]"),
    (('name = "rn10"', 'name = "rn11"'), "`$.reference_nodes` has no 'rn10'"),
])
def test_a_live_site_that_differs_from_the_recording_is_refused(tmp_path, change, key):
    text = SITE_FILE.read_text()
    assert change[0] in text
    path = tmp_path / "site.toml"
    path.write_text(text.replace(change[0], change[1], 1))
    with pytest.raises(ConfigError) as error:
        check_compatible(SITE, load_site(path), path)
    assert key in str(error.value) and str(path) in str(error.value)


def test_exported_live_site_is_the_recording_site_with_the_replay_gateway(tmp_path):
    site = msgspec.convert({
        "site": "flat", "dim": 2, "source": "imported",
        "outline": [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]],
        "reference_nodes": [{"name": "a1", "position": [0.0, 0.0], "address": 0x0001,
                             "height": 2.5},
                            {"name": "a2", "position": [4.0, 0.1], "height": 2.0}],
        "mobile_nodes": [{"name": "tag", "height": 1.25}],
        "formations": [{"name": "robot", "nodes": ["tag"], "body_offsets": [[0.0, 0.0]]}]}, Site)
    folder = tmp_path / "rec"
    with RecordingWriter(folder, site) as writer:
        writer.write_rss(T0, "a1", "tag", -50.0)
    path = tmp_path / "live.toml"
    assert cli.main(["replay", str(folder), "--export-site", str(path), "--gateway", "gw7"]) == 0
    live = load_site(path)
    assert live == msgspec.structs.replace(site, gateways=[Gateway(name="gw7")])
    assert path.read_text().startswith("# Live site file for the recording")
    check_compatible(site, live, path)


def test_a_live_site_without_the_recording_heights_is_refused(tmp_path):
    site = parse_site((REPO / "configs" / "site-heights.toml").read_text())
    with pytest.raises(ConfigError, match=r"`\$\.reference_nodes\[0\]\.height`: the recording's "
                                          r"site gives node heights"):
        check_compatible(site, LIVE, SITE_FILE)
    text = (REPO / "configs" / "site-heights.toml").read_text()
    path = tmp_path / "site.toml"
    path.write_text(text.replace('name = "mn2b"\naddress = 0x0222\nheight = 1.0',
                                 'name = "mn2b"\naddress = 0x0222\nheight = 1.1'))
    with pytest.raises(ConfigError, match=r"`\$\.mobile_nodes\[3\]\.height` of 'mn2b' is 1.1"):
        check_compatible(site, load_site(path), path)
