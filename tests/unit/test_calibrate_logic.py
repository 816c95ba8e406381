"""The calibration service's logic without Zenoh: samples, fit, state on disk (services/calibrate)."""

import argparse
import itertools
import logging
import os

import msgspec
import numpy as np
import pytest
from cofuse.services.calibrate import cli, state
from cofuse.services.calibrate.samples import (
    DEFAULT_LINK_RATE,
    LINK_BURST,
    FitError,
    FitSettings,
    SampleStore,
    SavedLink,
    SavedSamples,
)
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import CalibrationSamples, PathLossModelMsg, RssBatch
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.service import Counters
from cofuse.shared.site import load_site

SITE = load_site("configs/site.toml")
RNS = SITE.reference_nodes
TRUTH = LogDistance(A=-40.0, n=2.2, sigma=2.0)
# Receive gains of the RNs' radios (mean zero, as the fit reports them).
GAINS = dict(zip((rn.name for rn in RNS), np.linspace(-3.0, 3.0, len(RNS))))


def reports(rng: np.random.Generator, rounds: int, truth=TRUTH, gains=GAINS):
    """`rounds` reports of every RN hearing every other RN, as `cofuse ingest` publishes them."""
    out = []
    for k in range(rounds):
        for receiver in RNS:
            others = [rn for rn in RNS if rn is not receiver]
            d = [float(np.linalg.norm(np.subtract(rn.position, receiver.position))) for rn in others]
            rss = truth.mean_rss(np.array(d)) + gains.get(receiver.name, 0.0) \
                + rng.normal(0.0, truth.sigma, len(d))
            out.append(CalibrationSamples(t_ns=k + 1, gateway="gw0", beacon_seq=k,
                                          tx=[rn.name for rn in others],
                                          rx=[receiver.name] * len(others), distance_m=d,
                                          rss_dbm=rss.tolist()))
    return out


TICK = itertools.count()
"""Receive times one second apart: the rate limit never applies unless a test says otherwise."""


def store(per_link: int = 500) -> tuple[SampleStore, Counters]:
    counters = Counters()
    return SampleStore(SITE, per_link, counters), counters


def add_all(samples: SampleStore, messages) -> None:
    for message in messages:
        samples.add_calibration(message, next(TICK))


def test_the_fit_recovers_the_model_and_the_receive_gains():
    samples, _ = store()
    add_all(samples, reports(np.random.default_rng(1), 40))
    assert len(samples) == 40 * 90
    fitted = samples.fit(FitSettings(), t_ns=123)
    assert fitted.kind == "log" and fitted.fitted_at_ns == 123 and fitted.n_samples == 3600
    assert fitted.A == pytest.approx(TRUTH.A, abs=0.5)
    assert fitted.n == pytest.approx(TRUTH.n, abs=0.1)
    assert fitted.sigma == pytest.approx(TRUTH.sigma, rel=0.1)
    assert set(fitted.rx_offsets) == set(GAINS) and fitted.tx_offsets == {}
    for name, gain in GAINS.items():
        assert fitted.rx_offsets[name] == pytest.approx(gain, abs=0.4)
    assert samples.added_since_fit == 0


def test_without_offsets_one_A_serves_every_link():
    samples, _ = store()
    add_all(samples, reports(np.random.default_rng(2), 20, gains={}))
    fitted = samples.fit(FitSettings(offsets="none", max_range=20.0), t_ns=1)
    assert fitted.rx_offsets == {} and fitted.max_range == 20.0
    assert fitted.A == pytest.approx(TRUTH.A, abs=0.5)


def peer_batch(node: str, peer: str, rss: float) -> RssBatch:
    return RssBatch(t_ns=1, gateway="gw0", formation="cart1", node=node, beacon_seq=1,
                    rn=["rn01"], rss_dbm=[-60.0], peer=[peer], peer_rss_dbm=[rss])


def test_buddy_readings_join_the_fit_at_the_rigid_distance():
    samples, counters = store()
    rng = np.random.default_rng(3)
    add_all(samples, reports(rng, 10))
    # cart1's nodes are 0.5 m apart (body offsets (0, 0) and (0, -0.5)).
    close = float(TRUTH.mean_rss(np.array(0.5)))
    for _ in range(200):
        for node, peer in (("mn1a", "mn1b"), ("mn1b", "mn1a")):
            batch = peer_batch(node, peer, close + rng.normal(0, 2))
            assert samples.add_peer_readings(batch, next(TICK)) == 1
    fitted = samples.fit(FitSettings(), t_ns=1)
    assert fitted.n_samples == 900 + 400
    # The RNs' receive gains are offsets; the buddy links share A and pin the curve at 0.5 m.
    assert set(fitted.rx_offsets) == set(GAINS)
    assert fitted.A == pytest.approx(TRUTH.A, abs=0.3)
    assert fitted.n == pytest.approx(TRUTH.n, abs=0.1)
    # A node of another formation is no rigid link; a reading of 0 dBm is not a reading.
    foreign = RssBatch(t_ns=1, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=1,
                       rn=[], rss_dbm=[], peer=["mn2a"], peer_rss_dbm=[-50.0])
    assert samples.add_peer_readings(foreign, next(TICK)) == 0
    assert samples.add_peer_readings(peer_batch("mn1a", "mn1b", 0.0), next(TICK)) == 0
    assert counters["unknown_node"] == 1 and counters["out_of_range_rss"] == 1


def test_memory_is_bounded_per_link():
    samples, _ = store(per_link=5)
    add_all(samples, reports(np.random.default_rng(4), 20))
    assert len(samples) == 5 * 90
    assert samples.added_since_fit == 20 * 90


def test_links_the_site_does_not_know_are_dropped():
    samples, counters = store()
    report = CalibrationSamples(t_ns=1, gateway="gw0", beacon_seq=1, tx=["rn01", "ghost"],
                                rx=["rn02", "rn02"], distance_m=[5.0, 3.0], rss_dbm=[-60.0, -55.0])
    assert samples.add_calibration(report, next(TICK)) == 1
    assert counters["unknown_node"] == 1


def test_readings_at_a_single_distance_cannot_be_fitted():
    samples, _ = store()
    for _ in range(50):
        samples.add_peer_readings(peer_batch("mn1a", "mn1b", -35.0), next(TICK))
    with pytest.raises(FitError, match="two or more distances"):
        samples.fit(FitSettings(), t_ns=1)
    assert samples.added_since_fit == 0
    with pytest.raises(FitError, match="no calibration readings"):
        store()[0].fit(FitSettings(), t_ns=1)


def test_rss_rising_with_distance_is_not_a_model():
    samples, _ = store()
    rising = LogDistance(A=-80.0, n=-1.0, sigma=1.0)
    add_all(samples, reports(np.random.default_rng(5), 5, truth=rising, gains={}))
    with pytest.raises(FitError, match="exponent"):
        samples.fit(FitSettings(), t_ns=1)


def test_a_fit_no_fuser_would_accept_is_a_fit_error_not_a_crash():
    # Noise-free readings give σ ≈ 0, below the model message's 0.1 dB floor: the service must
    # keep its previous model rather than die on the message's validation.
    samples, _ = store()
    exact = LogDistance(A=-40.0, n=2.0, sigma=1e-9)
    add_all(samples, reports(np.random.default_rng(6), 5, truth=exact, gains={}))
    with pytest.raises(FitError, match="not a usable model"):
        samples.fit(FitSettings(offsets="none"), t_ns=1)


def forged_reports(messages: int, copies: int, truth=LogDistance(A=-20.2, n=3.97, sigma=0.15),
                   rng=None) -> list[CalibrationSamples]:
    """Issue 9's poisoning: `messages` reports, each with every RN link `copies` times, drawn
    from a made-up model with almost no noise."""
    rng = rng or np.random.default_rng(99)
    tx, rx, d = [], [], []
    for receiver in RNS:
        for rn in RNS:
            if rn is not receiver:
                tx.append(rn.name)
                rx.append(receiver.name)
                d.append(float(np.linalg.norm(np.subtract(rn.position, receiver.position))))
    d = np.array(d * copies)
    out = []
    for k in range(messages):
        rss = truth.mean_rss(d) + rng.normal(0.0, truth.sigma, d.size)
        out.append(CalibrationSamples(t_ns=k + 1, gateway="gw0", beacon_seq=k, tx=tx * copies,
                                      rx=rx * copies, distance_m=d.tolist(),
                                      rss_dbm=np.clip(rss, -119.0, -1.0).tolist()))
    return out


def honest(fitted) -> bool:
    return abs(fitted.A - TRUTH.A) < 1.0 and abs(fitted.n - TRUTH.n) < 0.15


def test_one_message_adds_at_most_one_reading_per_link():
    samples, counters = store()
    [flood] = forged_reports(1, copies=40)
    assert len(flood.tx) == 3600
    assert samples.add_calibration(flood, 0.0) == 90
    assert counters["duplicate_link"] == 3600 - 90


def test_a_burst_is_rate_limited_per_gateway_and_link():
    samples, counters = store()
    batch = peer_batch("mn1a", "mn1b", -30.0)
    kept = sum(samples.add_peer_readings(batch, 0.0) for _ in range(100))  # all at once
    assert kept == LINK_BURST and counters["rate_limited"] == 100 - LINK_BURST
    # Another link, or another gateway, has its own allowance.
    assert samples.add_peer_readings(peer_batch("mn1b", "mn1a", -30.0), 0.0) == 1
    two_gateways = SampleStore(msgspec.structs.replace(
        SITE, gateways=[*SITE.gateways, msgspec.structs.replace(SITE.gateways[0], name="gw1")]),
        500, Counters())
    assert sum(two_gateways.add_peer_readings(msgspec.structs.replace(batch, gateway=gateway), 0.0)
               for gateway in ("gw0", "gw1") for _ in range(100)) == 2 * LINK_BURST
    # Sustained, the link takes link_rate readings a second.
    kept = sum(samples.add_peer_readings(batch, k / 100) for k in range(1, 1001))  # 100/s, 10 s
    assert abs(kept - 10 * DEFAULT_LINK_RATE) <= LINK_BURST


def test_readings_must_match_the_surveyed_geometry_and_the_site_gateways():
    samples, counters = store()
    [report] = reports(np.random.default_rng(7), 1)[:1]
    wrong = msgspec.structs.replace(report, distance_m=[d + 0.5 for d in report.distance_m])
    assert samples.add_calibration(wrong, next(TICK)) == 0
    assert counters["distance_mismatch"] == len(report.tx)
    stranger = msgspec.structs.replace(report, gateway="gw-nobody-knows")
    assert samples.add_calibration(stranger, next(TICK)) == 0
    assert samples.add_peer_readings(msgspec.structs.replace(
        peer_batch("mn1a", "mn1b", -30.0), gateway="gw-nobody-knows"), next(TICK)) == 0
    assert counters["unknown_gateway"] == 2
    assert samples.add_calibration(report, next(TICK)) == len(report.tx)


def feed(samples: SampleStore, messages, every_s: float, start_s: float = 0.0) -> float:
    """Hand `messages` to the store `every_s` seconds apart from `start_s`; the last time."""
    t = start_s
    for message in messages:
        t += every_s
        samples.add_calibration(message, t)
    return t


def test_a_flood_of_forged_readings_does_not_take_the_model_over():
    samples, counters = store()
    # Ten minutes of honest reports, one RN a second (as `cofuse sim-coordinator` sends them).
    t = feed(samples, reports(np.random.default_rng(8), 60), every_s=1.0)
    assert honest(samples.fit(FitSettings(), t_ns=1))
    # Issue 9: 36,000 readings in 10 messages, sent at once. One reading per link per message
    # gets past the first check, LINK_BURST per link past the rate limit.
    feed(samples, forged_reports(10, copies=40), every_s=0.001, start_s=t + 10.0)
    assert counters["duplicate_link"] == 36_000 - 900
    assert counters["rate_limited"] == 900 - LINK_BURST * 90
    after = samples.fit(FitSettings(), t_ns=2)
    assert honest(after), (after.A, after.n)
    assert after.sigma == pytest.approx(TRUTH.sigma, rel=0.25)
    assert counters["outliers"] > 0  # the forged readings of long links carry no weight


def test_honest_readings_win_back_a_poisoned_model_without_a_restart():
    # Poisoned before any honest reading came (the worst case): the first fit is the forger's.
    samples, _ = store()
    t = feed(samples, forged_reports(10, copies=40), every_s=0.001)
    poisoned = samples.fit(FitSettings(), t_ns=1)
    assert not honest(poisoned) and poisoned.sigma < 0.5
    # Five minutes of honest reports outvote the flood: the fit is honest again.
    feed(samples, reports(np.random.default_rng(9), 30), every_s=1.0, start_s=t)
    recovered = samples.fit(FitSettings(), t_ns=2)
    assert honest(recovered), (recovered.A, recovered.n)


def test_a_jumping_rn_is_flagged_once_by_name(caplog):
    samples, counters = store()
    rng = np.random.default_rng(10)

    def heard(rss: float) -> CalibrationSamples:
        return CalibrationSamples(t_ns=1, gateway="gw0", beacon_seq=1, tx=["rn01"], rx=["rn03"],
                                  distance_m=[8.0], rss_dbm=[float(round(rss))])

    for _ in range(200):
        samples.add_calibration(heard(-60.0 + rng.normal(0.0, 3.0)), next(TICK))
    assert counters["rss_jumps"] == 0
    # rn03 is covered: 12 dB less from now on.
    with caplog.at_level(logging.WARNING, logger="cofuse.calibrate"):
        for _ in range(10):
            assert samples.add_calibration(heard(-72.0 + rng.normal(0.0, 3.0)), next(TICK)) == 1
    assert counters["rss_jumps"] >= 1 and counters["jumping_nodes"] == 1
    assert [r.getMessage().split(":")[0] for r in caplog.records] == ["rn03's readings jump"]


def test_the_readings_held_survive_a_snapshot_and_a_restore():
    samples, _ = store()
    add_all(samples, reports(np.random.default_rng(11), 5))
    samples.add_peer_readings(peer_batch("mn1a", "mn1b", -33.0), next(TICK))
    snapshot = samples.snapshot()
    again, counters = store(per_link=3)
    assert again.restore(msgspec.json.decode(msgspec.json.encode(snapshot),
                                             type=SavedSamples)) == 90 * 3 + 1
    assert again.added_since_fit == 0
    assert again.snapshot().links[0].rss_dbm == snapshot.links[0].rss_dbm[-3:]
    # A link whose length changed (a resurveyed RN) or another site's readings are left out.
    moved = msgspec.structs.replace(snapshot, links=[
        msgspec.structs.replace(snapshot.links[0], distance_m=snapshot.links[0].distance_m + 1)])
    resurveyed, counters = store()
    assert resurveyed.restore(moved) == 0 and counters["restored_links_dropped"] == 1
    elsewhere, counters = store()
    assert elsewhere.restore(msgspec.structs.replace(snapshot, site="elsewhere")) == 0
    assert counters["restored_links_dropped"] == len(snapshot.links)  # each link counted


NOW = 10**18  # 2001-09-09: the receiver's clock in the state tests


def model(**fields) -> PathLossModelMsg:
    values = dict(t_ns=NOW - 5, kind="log", A=-41.5, n=2.1, sigma=2.5, n_samples=700,
                  residual_sigma=2.5, fitted_at_ns=NOW - 6, rx_offsets={"rn01": 0.25})
    return PathLossModelMsg(**(values | fields))


def saved(rss=(-50.0, -51.0)) -> SavedSamples:
    return SavedSamples(site=SITE.site, links=[SavedLink(tx="rn01", rx="rn03", distance_m=8.0,
                                                         rss_dbm=list(rss))])


def test_state_round_trips_in_the_model_file_format(tmp_path):
    path = tmp_path / "deep" / "state.json"
    assert state.load_state(path, NOW) == state.LoadedState()
    state.save_state(path, model(), saved())
    loaded = state.load_state(path, NOW)
    assert loaded.model == model() and loaded.samples == saved() and loaded.set_aside == []
    # The same file is what `cofuse fuse --model` and `cofuse track --model` read.
    assert load_model(path).A == -41.5
    state.save_state(path, model(A=-39.0), None)
    assert state.load_state(path, NOW).model.A == -39.0
    assert sorted(os.listdir(path.parent)) == ["state.json", "state.samples.json"]


def test_a_failed_write_leaves_the_previous_state_whole(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    state.save_state(path, model(), saved())
    before = path.read_bytes(), state.samples_path(path).read_bytes()

    def disk_full(descriptor):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(state.os, "fsync", disk_full)
    with pytest.raises(OSError):
        state.save_state(path, model(A=-10.0), saved((-70.0,)))
    assert (path.read_bytes(), state.samples_path(path).read_bytes()) == before
    assert sorted(os.listdir(tmp_path)) == ["state.json", "state.samples.json"]


@pytest.mark.parametrize("content", [b"", b'{"kind": "log", "A": -41.5, "n"', b"\x00\xff garbage",
                                     b'{"kind": "log", "A": "loud"}'])
def test_an_unusable_state_is_moved_aside_and_the_service_starts_fresh(tmp_path, content, caplog):
    path = tmp_path / "state.json"
    path.write_bytes(content)
    with caplog.at_level(logging.WARNING, logger="cofuse.calibrate"):
        loaded = state.load_state(path, NOW)
    assert loaded.model is None and not path.exists()
    [aside] = loaded.set_aside
    assert aside.parent == tmp_path and aside.name.startswith("state.json.corrupt-")
    assert aside.read_bytes() == content
    assert "moved it to state.json.corrupt-" in caplog.text


def test_a_saved_model_with_an_implausible_time_is_moved_aside(tmp_path):
    path = tmp_path / "state.json"
    century_ns = 100 * 365 * 24 * 3600 * 10**9
    state.save_state(path, model(fitted_at_ns=NOW + century_ns), saved())
    loaded = state.load_state(path, NOW)
    assert loaded.model is None and loaded.samples == saved() and len(loaded.set_aside) == 1
    # A model saved months ago is still served.
    state.save_state(path, model(t_ns=NOW - 10**16, fitted_at_ns=NOW - 10**16), None)
    assert state.load_state(path, NOW).model is not None


def test_unusable_samples_are_moved_aside_and_the_model_kept(tmp_path):
    path = tmp_path / "state.json"
    state.save_state(path, model(), None)
    state.samples_path(path).write_text('{"site": "demo-2d", "links": [{"tx": "rn01"')
    loaded = state.load_state(path, NOW)
    assert loaded.model == model() and loaded.samples is None
    assert [p.name.split(".corrupt-")[0] for p in loaded.set_aside] == ["state.samples.json"]


def test_temporary_files_of_a_killed_write_are_removed_at_start(tmp_path):
    path = tmp_path / "state.json"
    state.save_state(path, model(), saved())
    for name in (".state.json.k3j4h5g6.tmp", ".state.samples.json.abcdefgh.tmp"):
        (tmp_path / name).write_text("half a fi")
    (tmp_path / "unrelated.tmp").write_text("not ours")
    assert state.load_state(path, NOW).model == model()
    assert sorted(os.listdir(tmp_path)) == ["state.json", "state.samples.json", "unrelated.tmp"]


def test_a_state_that_cannot_be_read_is_a_config_error(tmp_path):
    (tmp_path / "state.json").mkdir()
    with pytest.raises(ConfigError, match="state.json: cannot read the calibration state"):
        state.load_state(tmp_path / "state.json", NOW)


def config(**fields) -> cli.CalibrateConfig:
    return msgspec.structs.replace(cli.build_config(args()), **fields)


def test_a_restored_model_gives_way_only_to_a_fit_on_as_many_readings():
    settings = config(min_samples=100, refit_every=200)
    samples, _ = store()
    for report in reports(np.random.default_rng(12), 3):
        samples.add_calibration(report, next(TICK))  # 270 readings, all new
    saved_model = model(n_samples=2107)
    assert cli.fit_due(samples, None, None, settings)  # a first fit
    assert not cli.fit_due(samples, saved_model, saved_model, settings)  # 270 < 2107
    add_all(samples, reports(np.random.default_rng(13), 21))
    assert len(samples) == 2160 and cli.fit_due(samples, saved_model, saved_model, settings)
    # Once this run has fitted, every refit_every new readings.
    samples.fit(FitSettings(), t_ns=1)
    fitted = model(n_samples=10)
    assert not cli.fit_due(samples, fitted, saved_model, settings)
    add_all(samples, reports(np.random.default_rng(14), 3))
    assert cli.fit_due(samples, fitted, saved_model, settings)


def test_a_young_model_is_refitted_once_the_readings_doubled_then_every_refit_every():
    settings = config(min_samples=100, refit_every=500)
    samples, _ = store()
    add_all(samples, reports(np.random.default_rng(15), 3))  # 270 new readings
    samples.fit(FitSettings(), t_ns=1)
    for fitted_on, due_after in ((100, 100), (200, 200), (400, 400), (800, 500), (2000, 500)):
        fitted = model(n_samples=fitted_on)
        samples.added_since_fit = due_after - 1
        assert not cli.fit_due(samples, fitted, None, settings), fitted_on
        samples.added_since_fit = due_after
        assert cli.fit_due(samples, fitted, None, settings), fitted_on


def test_default_state_path_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert state.default_state_path("demo-2d") == tmp_path / "cofuse" / "calibration-demo-2d.json"


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize("argv, message", [
    (("--min-samples", "0"), "--min-samples"),
    (("--refit-every", "-5"), "--refit-every"),
    (("--max-range", "nan"), "--max-range"),
    (("--lead", "-1"), "--lead"),
    (("--lead", "31"), "--lead"),
    (("--link-rate", "0"), "--link-rate"),
    (("--link-rate", "inf"), "--link-rate"),
])
def test_bad_options_are_config_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        cli.build_config(args(*argv))
