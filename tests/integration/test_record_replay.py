"""Record and replay end to end, every part a real process on real ptys and a real router:

1. a live pipeline — simulated coordinator and IMUs on ptys, ingest, attitude, a calibration
   service serving its saved model, the fuser — is recorded with `cofuse record` (which also
   keeps the live estimates);
2. the recording is replayed with `cofuse replay` into a fresh router with a fresh fuser (whose
   only model is the one the replay serves) and a second recorder;
3. `cofuse track` runs over the recording.

The replayed fuser and `cofuse track` must give the live estimates: the same (formation, t_ns)
and positions within 1e-9 m; and recording the replay must give back the recording.

Why the IMUs are noise-free: the fuser takes each node's attitude sample nearest in time among
those that have *arrived* when a beacon round completes, and a sample stamped a millisecond
before the round may still be in flight from the attitude process (see docs/record-replay.md,
"What reproduces exactly"). On the paper-2d corridor the carts walk straight, so a noise-free IMU
reports one attitude per lap and that race cannot change a position.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import pytest
import zenoh

from cofuse.shared import keys
from cofuse.shared.config import load_site_config
from cofuse.services.replay.stream import LOOP_GAP_NS
from cofuse.shared.messages import AttitudeSample, Estimate, PathLossModelMsg, RssBatch, decode
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording import format_model
from cofuse.shared.tracker import seq_newer

from .conftest import (
    SITE_FILE,
    Collector,
    accepts,
    client_config,
    free_port,
    poll,
    wait_alive,
    wait_health,
)

pytestmark = pytest.mark.integration

SITE = load_site_config(SITE_FILE)
NAME = SITE.site
FORMATIONS = ("cart1", "cart2")
HOSTS = ("mn1a", "mn2a")
ROUNDS = 100  # 10 s of 10 Hz beacon rounds per formation
TOLERANCE_M = 1e-9


def _write_calibration_state(path: Path) -> None:
    """The model a calibration service restarted from its state file serves at once."""
    now = time.time_ns()
    path.write_text(format_model(PathLossModelMsg(
        t_ns=now, kind="log", A=PAPER_LOG.A, n=PAPER_LOG.n, sigma=PAPER_LOG.sigma,
        n_samples=2000, residual_sigma=PAPER_LOG.sigma, fitted_at_ns=now)) + "\n")


def _csv_positions(path: Path) -> dict[tuple[str, int], tuple[float, ...]]:
    """(formation, t_ns) -> host position, from estimates.csv or `cofuse track --out`."""
    with path.open(newline="") as f:
        return {(row["formation"], int(row["t_ns"])):
                tuple(float(row[c]) for c in ("x", "y", "z") if row[c] != "")
                for row in csv.DictReader(f)}


def _positions(estimates: list[Estimate]) -> dict[tuple[str, int], tuple[float, ...]]:
    return {(e.formation, e.t_ns): tuple(e.position) for e in estimates}


def _max_deviation(a: dict, b: dict) -> float:
    assert a.keys() == b.keys(), (sorted(set(a) - set(b))[:5], sorted(set(b) - set(a))[:5])
    return max(math.dist(a[k], b[k]) for k in a)


def _settled(collector: Collector, quiet_s: float, timeout: float) -> list:
    """The collector's messages once none has arrived for `quiet_s` seconds."""
    state = {"n": -1, "since": time.monotonic()}

    def quiet() -> list | None:
        got = collector.snapshot()
        if len(got) != state["n"]:
            state["n"], state["since"] = len(got), time.monotonic()
            return None
        return got if time.monotonic() - state["since"] >= quiet_s else None

    settled = poll(quiet, timeout, interval=0.05)
    assert settled is not None, f"{len(collector.snapshot())} messages, still arriving"
    return settled


def _stop(process, name: str) -> None:
    code, seconds = process.stop()
    assert code == 0 and seconds < 2.0, f"{name}: exit {code} after {seconds:.2f} s\n" \
                                         f"{process.output()}"


@pytest.mark.timeout(240)
def test_a_recorded_run_replays_and_tracks_to_the_live_estimates(router, session, launch,
                                                                 tmp_path):
    common = ["--site-config", SITE_FILE, "--connect", router.endpoint, "--health-period", "0.5"]
    state = tmp_path / "calibration.json"
    _write_calibration_state(state)
    live_rec = tmp_path / "live"

    # The consumers first, each holding the model before any reading flows.
    launch("calibrate", "--state", state, "--min-samples", "1000000000", *common)
    fuse = launch("fuse", *common)
    recorder = launch("record", "--out", live_rec, *common)
    live = Collector(session, keys.estimate(NAME), Estimate)
    for service in ("fuse", "record"):
        assert wait_health(session, NAME, service, "main", lambda c: c.get("models", 0) >= 1,
                           timeout=40), f"{service} has no model"

    # The IMUs before the coordinator: every beacon round then has its carrier's attitude.
    simulation = ["--scenario", "paper-2d", "--formations", "2", "--epoch", str(time.time())]
    attitude = Collector(session, keys.attitude(NAME), AttitudeSample)
    for node in HOSTS:
        link = tmp_path / f"imu-{node}"
        launch("sim-imu", "--node", node, "--port", f"pty:{link}", "--noise-deg", "0",
               *simulation, *common)
        assert poll(link.exists, 30), f"no pty for {node}"
        launch("attitude", "--node", node, "--port", link, *common)
    assert attitude.wait_for(lambda got: {s.node for s in got} == set(HOSTS), 30)
    coordinator_link = tmp_path / "gw0"
    coordinator = launch("sim-coordinator", "--port", f"pty:{coordinator_link}", *simulation,
                         *common)
    assert poll(coordinator_link.exists, 30), coordinator.output()
    ingest = launch("ingest", "--gateway", "gw0", "--port", coordinator_link, *common)

    def enough(got: list[Estimate]) -> bool:
        return all(sum(e.formation == f for e in got) >= ROUNDS for f in FORMATIONS)

    assert live.wait_for(enough, 60), f"{len(live.snapshot())} live estimates\n{fuse.output()}"
    _stop(coordinator, "sim-coordinator")
    _stop(ingest, "ingest")
    live_estimates = _settled(live, quiet_s=1.0, timeout=10)  # the last round's idle flush too
    _stop(recorder, "record")
    _stop(fuse, "fuse")
    live_positions = _positions(live_estimates)
    assert _csv_positions(live_rec / "estimates.csv") == live_positions  # recorded exactly

    # A fresh pipeline: its own router, a fuser that knows no model, a second recorder.
    port = free_port()
    second = launch("router", "--listen", f"tcp/127.0.0.1:{port}", "--site-config", SITE_FILE)
    assert poll(lambda: accepts(port), 20), second.output()
    fresh = ["--site-config", SITE_FILE, "--connect", f"tcp/127.0.0.1:{port}"]
    replay_rec = tmp_path / "replayed"
    with zenoh.open(client_config(f"tcp/127.0.0.1:{port}")) as fresh_session:
        replayed = Collector(fresh_session, keys.estimate(NAME), Estimate)
        fuse2 = launch("fuse", *fresh)
        recorder2 = launch("record", "--out", replay_rec, *fresh)
        for service in ("fuse", "record"):  # a Health comes once its subscriptions are made
            assert wait_health(fresh_session, NAME, service, "main", lambda c: True, 40)
        player = launch("replay", live_rec, *fresh)
        assert player.wait(60) == 0, player.output()
        replay_estimates = _settled(replayed, quiet_s=1.0, timeout=20)
        _stop(recorder2, "record (replay)")
        _stop(fuse2, "fuse (replay)")

    tracker = launch("track", live_rec, "--out", tmp_path / "tracked.csv")
    assert tracker.wait(60) == 0, tracker.output()

    replay_deviation = _max_deviation(live_positions, _positions(replay_estimates))
    track_deviation = _max_deviation(live_positions, _csv_positions(tmp_path / "tracked.csv"))
    print(f"{len(live_positions)} live estimates; replay max deviation {replay_deviation!r} m; "
          f"cofuse track max deviation {track_deviation!r} m")
    assert len(live_positions) >= 2 * ROUNDS
    assert replay_deviation <= TOLERANCE_M
    assert track_deviation <= TOLERANCE_M

    # Recording the replay gives the recording back.
    for name in ("site.toml", "model.json", "attitude.csv", "truth.csv"):
        assert (replay_rec / name).read_bytes() == (live_rec / name).read_bytes(), name
    # RN-to-RN and beacon rows of one instant come from two subscriptions: their order may differ.
    assert sorted((replay_rec / "rss.csv").read_text().splitlines()) == \
        sorted((live_rec / "rss.csv").read_text().splitlines())
    assert _csv_positions(replay_rec / "estimates.csv") == _positions(replay_estimates)


def _small_recording(folder: Path, rounds: int = 20) -> PathLossModelMsg:
    """Two seconds of cart1 beacons with attitude and truth, and a model; returns the model."""
    from cofuse.services.record.sites import recording_site
    from cofuse.shared.recording import RecordingWriter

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
    model = _small_recording(tmp_path / "rec")
    batches = Collector(session, keys.rss(NAME, "cart1", "replay"), RssBatch)
    arrivals: list[float] = []
    session.declare_subscriber(keys.rss(NAME, "cart1", "replay"),
                               lambda _sample: arrivals.append(time.monotonic()))
    player = launch("replay", tmp_path / "rec", "--loop", "--speed", "4", "--lead-in", "0",
                    "--site-config", SITE_FILE, "--connect", router.endpoint)
    assert wait_alive(session, keys.alive(NAME, "replay", "main"), 30), player.output()
    # A fuser started now would ask for the current model and get the recording's.
    replies = poll(lambda: [r.ok for r in session.get(keys.calibration_model(NAME), timeout=2.0)
                            if r.ok is not None], 10)
    assert replies and decode(PathLossModelMsg, replies[0].payload).A == model.A
    per_lap = 2 * 20
    assert batches.wait_for(lambda got: len(got) >= 2 * per_lap + 2, 30), player.output()
    code, seconds = player.stop()
    assert code == 0 and seconds < 2.0, f"exit {code} after {seconds:.2f} s"
    got = batches.snapshot()
    # Paced: lap 0's 1.9 s of beacons take 1.9 / 4 s; late is possible, early is not.
    assert arrivals[per_lap - 1] - arrivals[0] >= 1.9 / 4 - 0.05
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
