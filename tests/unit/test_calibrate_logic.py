"""The calibration service's logic without Zenoh: samples, fit, state on disk (services/calibrate)."""

import argparse
import os

import numpy as np
import pytest

from cofuse.services.calibrate import cli, state
from cofuse.services.calibrate.samples import FitError, FitSettings, SampleStore
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import CalibrationSamples, PathLossModelMsg, RssBatch
from cofuse.shared.pathloss import LogDistance
from cofuse.shared.recording import load_model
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


def store(per_link: int = 500) -> tuple[SampleStore, Counters]:
    counters = Counters()
    return SampleStore(SITE, per_link, counters), counters


def test_the_fit_recovers_the_model_and_the_receive_gains():
    samples, _ = store()
    for report in reports(np.random.default_rng(1), 40):
        samples.add_calibration(report)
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
    for report in reports(np.random.default_rng(2), 20, gains={}):
        samples.add_calibration(report)
    fitted = samples.fit(FitSettings(offsets="none", max_range=20.0), t_ns=1)
    assert fitted.rx_offsets == {} and fitted.max_range == 20.0
    assert fitted.A == pytest.approx(TRUTH.A, abs=0.5)


def peer_batch(node: str, peer: str, rss: float) -> RssBatch:
    return RssBatch(t_ns=1, gateway="gw0", formation="cart1", node=node, beacon_seq=1,
                    rn=["rn01"], rss_dbm=[-60.0], peer=[peer], peer_rss_dbm=[rss])


def test_buddy_readings_join_the_fit_at_the_rigid_distance():
    samples, counters = store()
    rng = np.random.default_rng(3)
    for report in reports(rng, 10):
        samples.add_calibration(report)
    # cart1's nodes are 0.5 m apart (body offsets (0, 0) and (0, -0.5)).
    close = float(TRUTH.mean_rss(np.array(0.5)))
    for _ in range(200):
        assert samples.add_peer_readings(peer_batch("mn1a", "mn1b", close + rng.normal(0, 2))) == 1
        assert samples.add_peer_readings(peer_batch("mn1b", "mn1a", close + rng.normal(0, 2))) == 1
    fitted = samples.fit(FitSettings(), t_ns=1)
    assert fitted.n_samples == 900 + 400
    # The RNs' receive gains are offsets; the buddy links share A and pin the curve at 0.5 m.
    assert set(fitted.rx_offsets) == set(GAINS)
    assert fitted.A == pytest.approx(TRUTH.A, abs=0.3)
    assert fitted.n == pytest.approx(TRUTH.n, abs=0.1)
    # A node of another formation is no rigid link; a reading of 0 dBm is not a reading.
    foreign = RssBatch(t_ns=1, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=1,
                       rn=[], rss_dbm=[], peer=["mn2a"], peer_rss_dbm=[-50.0])
    assert samples.add_peer_readings(foreign) == 0
    assert samples.add_peer_readings(peer_batch("mn1a", "mn1b", 0.0)) == 0
    assert counters["unknown_node"] == 1 and counters["out_of_range_rss"] == 1


def test_memory_is_bounded_per_link():
    samples, _ = store(per_link=5)
    for report in reports(np.random.default_rng(4), 20):
        samples.add_calibration(report)
    assert len(samples) == 5 * 90
    assert samples.added_since_fit == 20 * 90


def test_links_the_site_does_not_know_are_dropped():
    samples, counters = store()
    report = CalibrationSamples(t_ns=1, gateway="gw0", beacon_seq=1, tx=["rn01", "ghost"],
                                rx=["rn02", "rn02"], distance_m=[5.0, 3.0], rss_dbm=[-60.0, -55.0])
    assert samples.add_calibration(report) == 1
    assert counters["unknown_node"] == 1


def test_readings_at_a_single_distance_cannot_be_fitted():
    samples, _ = store()
    for _ in range(50):
        samples.add_peer_readings(peer_batch("mn1a", "mn1b", -35.0))
    with pytest.raises(FitError, match="two or more distances"):
        samples.fit(FitSettings(), t_ns=1)
    assert samples.added_since_fit == 0
    with pytest.raises(FitError, match="no calibration readings"):
        store()[0].fit(FitSettings(), t_ns=1)


def test_rss_rising_with_distance_is_not_a_model():
    samples, _ = store()
    rising = LogDistance(A=-80.0, n=-1.0, sigma=1.0)
    for report in reports(np.random.default_rng(5), 5, truth=rising, gains={}):
        samples.add_calibration(report)
    with pytest.raises(FitError, match="exponent"):
        samples.fit(FitSettings(), t_ns=1)


def test_a_fit_no_fuser_would_accept_is_a_fit_error_not_a_crash():
    # Noise-free readings give σ ≈ 0, below the model message's 0.1 dB floor: the service must
    # keep its previous model rather than die on the message's validation.
    samples, _ = store()
    exact = LogDistance(A=-40.0, n=2.0, sigma=1e-9)
    for report in reports(np.random.default_rng(6), 5, truth=exact, gains={}):
        samples.add_calibration(report)
    with pytest.raises(FitError, match="not a usable model"):
        samples.fit(FitSettings(offsets="none"), t_ns=1)


def model(**fields) -> PathLossModelMsg:
    values = dict(t_ns=5, kind="log", A=-41.5, n=2.1, sigma=2.5, n_samples=700,
                  residual_sigma=2.5, fitted_at_ns=4, rx_offsets={"rn01": 0.25})
    return PathLossModelMsg(**(values | fields))


def test_state_round_trips_in_the_model_file_format(tmp_path):
    path = tmp_path / "deep" / "state.json"
    assert state.load_state(path) is None
    state.save_state(path, model())
    assert state.load_state(path) == model()
    # The same file is what `cofuse fuse --model` and `cofuse track --model` read.
    assert load_model(path).A == -41.5
    state.save_state(path, model(A=-39.0))
    assert state.load_state(path).A == -39.0
    assert os.listdir(path.parent) == ["state.json"]


def test_a_failed_write_leaves_the_previous_state_whole(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    state.save_state(path, model())
    before = path.read_bytes()

    def disk_full(descriptor):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(state.os, "fsync", disk_full)
    with pytest.raises(OSError):
        state.save_state(path, model(A=-10.0))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["state.json"]


def test_a_corrupt_state_is_a_config_error_naming_the_file(tmp_path):
    path = tmp_path / "state.json"
    path.write_text('{"kind": "log", "A": "loud"}')
    with pytest.raises(ConfigError, match=r"state.json.*start afresh"):
        state.load_state(path)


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
])
def test_bad_options_are_config_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        cli.build_config(args(*argv))
