"""Record and replay end to end, every part a real process on real ptys and a real router:

1. `cofuse up` runs the whole simulated pipeline with its defaults — noisy IMUs, a calibration
   service that fits its first model during the run and refits it — and records it with
   `--record` (the recorder also keeps the live estimates, estimates.csv);
2. the recording is replayed with `cofuse replay` into a fresh router with a fresh fuser (whose
   only models are the ones the replay publishes) and a second recorder;
3. `cofuse track` runs over the recording.

The replayed fuser and `cofuse track` must give the live estimates: the same (formation, t_ns)
and positions within 1e-9 m (issue 5's acceptance); and recording the replay must give back the
recording. It holds because the fuser decides in message time only (docs/record-replay.md).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from cofuse.services.replay.stream import LOOP_GAP_NS
from cofuse.shared import keys
from cofuse.shared.messages import PathLossModelMsg, RssBatch, decode
from cofuse.shared.site import load_site
from cofuse.shared.tracking.rounds import seq_newer

from .conftest import (
    SITE_FILE,
    Collector,
    Stopwatch,
    accepts,
    client_config,
    free_port,
    poll,
    stops_cleanly,
    wait_alive,
    wait_health,
)

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
NAME = SITE.site
TOLERANCE_M = 1e-9
# Long enough for the calibration service's first refit (every 500 readings, ~10 s after the
# first fit) to come into force a second before the end.
UP_DURATION_S = 15


def _csv_positions(path: Path) -> dict[tuple[str, int], tuple[float, ...]]:
    """(formation, t_ns) -> host position, from estimates.csv or `cofuse track --out`."""
    with path.open(newline="") as f:
        return {(row["formation"], int(row["t_ns"])):
                tuple(float(row[c]) for c in ("x", "y", "z") if row[c] != "")
                for row in csv.DictReader(f)}


def _rows_per_key(path: Path, key_of: Callable[[dict[str, str]], str]) -> dict[str, list[str]]:
    """The lines of a recording's table grouped by the Zenoh key their messages came on, each
    group in file order, the header under "". Zenoh keeps the order of each key's samples, not
    across keys: rows of one instant from two keys may be written in either order."""
    lines = path.read_text().splitlines()
    grouped: dict[str, list[str]] = {"": lines[:1]}
    for row, line in zip(csv.DictReader(lines), lines[1:], strict=True):
        grouped.setdefault(key_of(row), []).append(line)
    return grouped


def _max_deviation(a: dict, b: dict) -> float:
    assert a.keys() == b.keys(), (sorted(set(a) - set(b))[:5], sorted(set(b) - set(a))[:5])
    return max(math.dist(a[k], b[k]) for k in a)


@pytest.mark.timeout(240)
def test_a_cofuse_up_run_replays_and_tracks_to_its_live_estimates(launch, tmp_path):
    live_rec = tmp_path / "live"
    run_dir = tmp_path / "run"
    up = launch("up", "--scenario", "paper-2d", "--formations", "2", "--duration",
                str(UP_DURATION_S), "--record", live_rec, "--no-viewer", "--run-dir", run_dir,
                "--status-period", "5")
    assert up.wait(UP_DURATION_S + 120) == 0, up.output()
    live = _csv_positions(live_rec / "estimates.csv")
    # What the run exercised: noisy attitude, a first model fitted during the run (no
    # model.json: the rounds before it are not tracked) and a refit in force before the end.
    assert not (live_rec / "model.json").exists()
    models = [json.loads(line) for line in (live_rec / "model-updates.jsonl").read_text().split()]
    assert len(models) >= 2 and all(m["valid_from_ns"] > m["t_ns"] for m in models), models
    assert max(t for _, t in live) >= models[1]["valid_from_ns"], "the refit never applied"
    assert min(t for _, t in live) >= models[0]["valid_from_ns"]
    with (live_rec / "attitude.csv").open() as f:
        yaws = {row["yaw"] for row in csv.DictReader(f) if row["node"] == "mn1a"}
    # 0.1° of noise on every sample, in the WT901's steps of 0.0055°: dozens of headings on a
    # straight corridor walk (a noise-free IMU reports one per lap).
    assert len(yaws) > 20

    # A fresh pipeline: its own router, a fuser that knows no model, a second recorder.
    site_file = run_dir / "site.toml"
    port = free_port()
    router = launch("router", "--listen", f"tcp/127.0.0.1:{port}", "--site-config", site_file)
    assert poll(lambda: accepts(port), 20), router.output()
    fresh = ["--site-config", site_file, "--connect", f"tcp/127.0.0.1:{port}"]
    replay_rec = tmp_path / "replayed"
    site = load_site(site_file).site
    with zenoh.open(client_config(f"tcp/127.0.0.1:{port}")) as session:
        fuse = launch("fuse", *fresh, "--health-period", "0.5",
                      "--settings", live_rec / "settings.toml")  # as the live run fused
        recorder = launch("record", "--out", replay_rec, *fresh, "--health-period", "0.5")
        for service in ("fuse", "record"):  # a Health comes once its subscriptions are made
            assert wait_health(session, site, service, "main", lambda c: True, 40)
        player = launch("replay", live_rec, *fresh)
        assert player.wait(60) == 0, player.output()
        stops_cleanly(fuse, "fuse (replay)")  # fuses and publishes what it still holds
        assert poll(lambda: wait_health(session, site, "record", "main",
                                        lambda c: c.get("estimates", 0) >= len(live), 1), 10), \
            f"{len(live)} live estimates; the replay's: {fuse.output()}"
        stops_cleanly(recorder, "record (replay)")
        stops_cleanly(router, "router (replay)")

    tracker = launch("track", live_rec, "--out", tmp_path / "tracked.csv")
    assert tracker.wait(60) == 0, tracker.output()

    replay_deviation = _max_deviation(live, _csv_positions(replay_rec / "estimates.csv"))
    track_deviation = _max_deviation(live, _csv_positions(tmp_path / "tracked.csv"))
    print(f"\n{len(live)} live estimates of a cofuse up run ({len(models)} models); replay max "
          f"deviation {replay_deviation!r} m; cofuse track max deviation {track_deviation!r} m")
    # Both formations fused live at 10 Hz from the first model on, for long enough to matter
    # (when the first model comes depends on the machine's load, not on the code).
    times: dict[str, list[int]] = {}
    for name, t in live:
        times.setdefault(name, []).append(t)
    assert set(times) == {"cart1", "cart2"}, set(times)
    for name, stamps in times.items():
        span_s = (max(stamps) - min(stamps)) / 1e9
        assert span_s >= 5.0 and len(stamps) >= 10 * span_s - 1, (name, len(stamps), span_s)
    assert replay_deviation <= TOLERANCE_M
    assert track_deviation <= TOLERANCE_M

    # Recording the replay gives the recording back, in order on each key: the site and the
    # models (one key each) to the byte; attitude per node, truth per formation, readings per
    # formation and RN-to-RN readings per gateway.
    for name in ("site.toml", "model-updates.jsonl"):
        assert (replay_rec / name).read_bytes() == (live_rec / name).read_bytes(), name
    formation_of = {node: f.name for f in load_site(site_file).formations for node in f.nodes}

    def rss_key(row: dict[str, str]) -> str:
        return next((formation_of[row[end]] for end in ("receiver", "transmitter")
                     if row[end] in formation_of), "calibration")

    for name, key_of in (("attitude.csv", lambda row: row["node"]),
                         ("truth.csv", lambda row: row["target"]), ("rss.csv", rss_key)):
        replayed, recorded = (_rows_per_key(rec / name, key_of) for rec in (replay_rec, live_rec))
        assert replayed.keys() == recorded.keys(), name
        for key, rows in recorded.items():
            assert replayed[key] == rows, (name, key)


def _small_recording(folder: Path, rounds: int = 20) -> PathLossModelMsg:
    """`rounds` beacons of cart1 (10 Hz) with attitude and truth, and a model; returns the model."""
    from cofuse.services.record.sites import recording_site
    from cofuse.shared.recording.writer import RecordingWriter

    model = PathLossModelMsg(t_ns=1, kind="log", A=-40.0, n=2.0, sigma=3.0, n_samples=10,
                             residual_sigma=3.0, fitted_at_ns=2)
    site = recording_site(SITE, source="integration test")
    with RecordingWriter(folder, site, beacon_seq=True, model=model) as writer:
        for k in range(rounds):
            t = 10**18 + k * 100_000_000
            writer.write_attitude(t - 1000, "mn1a", 0.0, 0.0, 0.0)
            for node in ("mn1a", "mn1b"):
                for rn, rss in (("rn01", -50.0 - k / 10), ("rn02", -60.0), ("rn03", -65.0)):
                    writer.write_rss(t, rn, node, rss, k)
            writer.write_truth(t, "cart1", [1.0 + 0.05 * k, 3.0])
    return model


@pytest.mark.timeout(120)
def test_replay_loops_serves_its_model_and_stops_on_sigterm(router, session, launch, tmp_path):
    rounds, speed = 60, 4
    model = _small_recording(tmp_path / "rec", rounds)
    batches = Collector(session, keys.rss(NAME, "cart1", "replay"), RssBatch)
    # The router stamps every sample as it passes (Zenoh routers timestamp by default): when the
    # replay sent it, give or take the loopback, not when this process got round to a callback.
    passed: list[float] = []
    session.declare_subscriber(keys.rss(NAME, "cart1", "replay"),
                               lambda s: passed.append(s.timestamp.get_time().timestamp()))
    took = Stopwatch()
    player = launch("replay", tmp_path / "rec", "--loop", "--speed", str(speed), "--lead-in", "0",
                    "--site-config", SITE_FILE, "--connect", router.endpoint)
    assert wait_alive(session, keys.alive(NAME, "replay", "main"), 60), player.output()
    # A fuser started now would ask for the current model and get the recording's.
    replies = poll(lambda: [r.ok for r in session.get(keys.calibration_model(NAME), timeout=2.0)
                            if r.ok is not None], 30)
    assert replies and decode(PathLossModelMsg, replies[0].payload).A == model.A
    per_lap = 2 * rounds
    assert batches.wait_for(lambda got: len(got) >= 2 * per_lap + 2, 60), player.output()
    took.stop()
    stops_cleanly(player)
    got = batches.snapshot()
    # Paced: lap 0's beacons span (rounds - 1) / 10 s of message time and go out over that / speed
    # of wall time; late is possible, early is not (but for 50 ms of jitter on an idle machine).
    lap_s = (rounds - 1) * 0.1 / speed
    assert passed[per_lap - 1] - passed[0] >= lap_s - 0.05 * took.slowdown, \
        (passed[per_lap - 1] - passed[0], str(took))
    lap0, lap1 = got[per_lap - 1], got[per_lap]
    assert seq_newer(lap1.beacon_seq, lap0.beacon_seq)
    assert lap1.t_ns - lap0.t_ns > LOOP_GAP_NS
    assert [b.rss_dbm for b in got[per_lap:2 * per_lap]] == [b.rss_dbm for b in got[:per_lap]]


@pytest.mark.timeout(120)
def test_record_stops_after_its_duration_and_refuses_bad_input(router, launch, tmp_path):
    common = ["--site-config", SITE_FILE, "--connect", router.endpoint]
    recorder = launch("record", "--out", tmp_path / "rec", "--duration", "1", *common)
    assert recorder.wait(30) == 0, recorder.output()
    assert (tmp_path / "rec" / "site.toml").is_file()
    again = launch("record", "--out", tmp_path / "rec", *common)
    assert again.wait(30) == 2 and "--overwrite" in again.output()

    _small_recording(tmp_path / "bad")
    rss = tmp_path / "bad" / "rss.csv"
    lines = rss.read_text().splitlines()
    assert ",-60.0," in lines[2]
    lines[2] = lines[2].replace(",-60.0,", ",loud,")
    rss.write_text("\n".join(lines) + "\n")
    player = launch("replay", tmp_path / "bad", *common)
    assert player.wait(30) == 2
    assert f"{rss}:3:4" in player.output(), player.output()
