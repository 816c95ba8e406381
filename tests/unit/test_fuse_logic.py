"""The fuser's logic without Zenoh: payload bytes in, Estimates out (services/fuse)."""

import argparse

import msgspec
import numpy as np
import pytest
from cofuse.services.fuse import cli
from cofuse.services.fuse.current_model import CurrentModel
from cofuse.services.fuse.fusion import Fuser
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import (
    AttitudeSample,
    PathLossModelMsg,
    RssBatch,
    decode,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording.model_file import format_model
from cofuse.shared.service import Counters
from cofuse.shared.site import Site, load_site
from cofuse.shared.tracking.settings import TrackingSettings, load_settings

SITE = load_site("configs/site.toml")
RN = [rn.name for rn in SITE.reference_nodes]
RN_POSITIONS = np.array([rn.position for rn in SITE.reference_nodes])
CART = SITE.formation_by_name["cart1"]
T0 = 1_800_000_000_000_000_000
PERIOD = 100_000_000


def model(A=PAPER_LOG.A, fitted_at_ns=1, **fields) -> PathLossModelMsg:
    return PathLossModelMsg(t_ns=fitted_at_ns, kind="log", A=A, n=PAPER_LOG.n,
                            sigma=PAPER_LOG.sigma, n_samples=100, residual_sigma=PAPER_LOG.sigma,
                            fitted_at_ns=fitted_at_ns, **fields)


def beacon(node: str, seq: int, host: np.ndarray, yaw: float = 0.0, t_ns: int | None = None,
           path_loss=PAPER_LOG) -> bytes:
    """The noiseless RssBatch of `node` of cart1 with the host at `host`, carrier heading yaw."""
    i = CART.nodes.index(node)
    c, s = np.cos(yaw), np.sin(yaw)
    offset = np.array([[c, -s], [s, c]]) @ np.array(CART.body_offsets[i])
    rss = path_loss.mean_rss(np.linalg.norm(RN_POSITIONS - (host + offset), axis=1))
    return encode(RssBatch(t_ns=T0 + seq * PERIOD if t_ns is None else t_ns, gateway="gw0",
                           formation="cart1", node=node, beacon_seq=seq, rn=RN,
                           rss_dbm=rss.tolist()))


def attitude(node: str, t_ns: int, yaw: float) -> bytes:
    return encode(AttitudeSample(t_ns=t_ns, formation="cart1", node=node, roll=0.0, pitch=0.0,
                                 yaw=yaw))


def make_fuser(settings: TrackingSettings = TrackingSettings(), site: Site = SITE,
               formations=None) -> tuple[Fuser, Counters]:
    counters = Counters(cli.COUNTERS)
    chosen = [site.formation_by_name["cart1"]] if formations is None else formations
    return Fuser(site, chosen, settings, model(), counters), counters


def round_of(fuser: Fuser, seq: int, host, now: float = 0.0, yaw: float = 0.0):
    estimates = []
    for node in CART.nodes:
        estimates += fuser.rss(beacon(node, seq, np.asarray(host), yaw), now)
    return estimates


def test_a_round_is_fused_once_every_node_reported():
    fuser, counters = make_fuser()
    assert fuser.rss(beacon("mn1a", 0, np.array([4.0, 3.0])), 0.0) == []
    [estimate] = fuser.rss(beacon("mn1b", 0, np.array([4.0, 3.0])), 0.0)
    assert estimate.formation == "cart1" and estimate.t_ns == T0
    assert estimate.node == ["mn1a", "mn1b"]
    assert estimate.readings_used == 2 * len(RN)
    assert estimate.covariance_dim == 4 and len(estimate.covariance) == 16
    assert counters["batches"] == 2 and counters["epochs"] == 1


def test_noiseless_rounds_converge_on_the_carrier():
    fuser, _ = make_fuser()
    host = np.array([4.0, 3.0])
    for seq in range(30):
        [estimate] = round_of(fuser, seq, host)
    assert np.linalg.norm(np.subtract(estimate.position, host)) < 0.05
    np.testing.assert_allclose(estimate.node_position[1], host + [0.0, -0.5], atol=0.05)


def test_without_attitude_the_estimate_is_flagged_stale_and_counted():
    fuser, counters = make_fuser()
    [estimate] = round_of(fuser, 0, [4.0, 3.0])
    assert estimate.attitude_stale and estimate.attitude_age_ns == -1
    assert counters["attitude_stale"] == 1


def test_fresh_attitude_is_used_and_an_old_one_is_stale():
    fuser, counters = make_fuser(TrackingSettings(max_attitude_age=0.2))
    assert fuser.attitude_sample(attitude("mn1a", T0 - 50_000_000, np.pi / 2), 0.0) == []
    assert round_of(fuser, 0, [4.0, 3.0], yaw=np.pi / 2) == []  # waits for mn1a's next sample
    [estimate] = fuser.attitude_sample(attitude("mn1a", T0 + 80_000_000, np.pi / 2), 0.0)
    assert not estimate.attitude_stale and estimate.attitude_age_ns == 50_000_000  # the nearer
    # Yaw +90° turns mn1b's body offset (0, -0.5) into (0.5, 0) in the site frame.
    np.testing.assert_allclose(np.subtract(estimate.node_position[1], estimate.position),
                               [0.5, 0.0], atol=1e-9)
    # 0.22 s after the last sample: beyond the 0.2 s limit. The IMU has gone quiet, so the
    # round waits until the message clock or, here, the wall clock says no sample can come.
    assert round_of(fuser, 3, [4.0, 3.0], yaw=np.pi / 2) == []
    assert fuser.release_due(0.1) == []
    [late] = fuser.release_due(0.2)
    assert late.attitude_stale
    np.testing.assert_allclose(np.subtract(late.node_position[1], late.position), [0.5, 0.0],
                               atol=1e-9)
    assert counters["attitude_stale"] == 1 and counters["attitude_samples"] == 2


def test_a_round_stops_waiting_once_the_attitude_clock_is_past_the_maximum_age():
    fuser, _ = make_fuser(TrackingSettings(max_attitude_age=0.2))
    fuser.attitude_sample(attitude("mn1a", T0 - 10_000_000, 0.0), 0.0)
    assert round_of(fuser, 0, [4.0, 3.0]) == []
    assert round_of(fuser, 3, [4.0, 3.0]) == []     # RSS moves no clock: round 0 still waits
    assert fuser.release_due(0.0) == []
    # mn1b's IMU reports past T0 + 0.2 s: a sample of mn1a stamped within 0.2 s of T0 would
    # have come before it.
    [first] = fuser.attitude_sample(attitude("mn1b", T0 + 200_000_001, 0.0), 0.0)
    assert first.t_ns == T0 and not first.attitude_stale and first.attitude_age_ns == 10_000_000
    assert fuser.release_due(0.0) == []             # round 3, at T0 + 0.3 s, still waits


def _traffic(rounds: int = 30, seed: int = 2) -> list[tuple[str, bytes, int]]:
    """(kind, payload, t_ns) of cart1 turning on the spot at 4, 3: two IMUs at 20 Hz with 0.1°
    noise, phases apart, and the beacon rounds at 10 Hz, in time order."""
    rng = np.random.default_rng(seed)
    items = []
    for k in range(2 * rounds + 4):
        for i, node in enumerate(CART.nodes):
            t = T0 - PERIOD + k * PERIOD // 2 + (7 + 13 * i) * 1_000_000
            yaw = 0.02 * (t - T0) / PERIOD + rng.normal(0, np.radians(0.1))
            items.append(("attitude", attitude(node, t, yaw), t))
    for seq in range(rounds):
        for i, node in enumerate(CART.nodes):
            t = T0 + seq * PERIOD + i * 3_000_000
            items.append(("rss", beacon(node, seq, np.array([4.0, 3.0]), 0.02 * seq, t), t))
    return sorted(items, key=lambda item: item[2])


def _fuse_in_order(arrivals, fuser: Fuser, models=()) -> list:
    models = dict(models)  # arrival index -> model added before that item
    estimates = []
    for k, (kind, payload, _) in enumerate(arrivals):
        if k in models:
            fuser.add_model(models[k])
        estimates += (fuser.rss if kind == "rss" else fuser.attitude_sample)(payload, 0.0)
    return estimates + fuser.flush()


def _key(estimates) -> list:
    return [(e.t_ns, e.position, e.covariance, e.attitude_age_ns) for e in estimates]


def test_arrival_order_of_rss_and_attitude_does_not_change_the_estimates():
    """Each stream in its own order but the streams interleaved at random (each message up to
    30 ms late), as zenoh-python's per-subscription threads fill the fuser's inbox."""
    traffic = _traffic()
    in_order = _key(_fuse_in_order(traffic, make_fuser()[0]))
    assert len(in_order) == 30
    for seed in range(5):
        delays = np.random.default_rng(seed)
        arrived = {"rss": 0, "attitude": 0}
        timed = []
        for kind, payload, t in traffic:
            arrived[kind] = max(arrived[kind], t + int(delays.uniform(0, 30e6)))
            timed.append((arrived[kind], kind, payload, t))
        shuffled = [(kind, payload, t) for _, kind, payload, t in sorted(timed, key=lambda x: x[0])]
        assert shuffled != traffic
        assert _key(_fuse_in_order(shuffled, make_fuser()[0])) == in_order


def test_a_refit_applies_from_its_valid_from_whenever_it_arrives():
    traffic = _traffic()
    switch = T0 + 12 * PERIOD
    refit = model(A=PAPER_LOG.A - 4.0, fitted_at_ns=2, valid_from_ns=switch)
    rss_index = [k for k, item in enumerate(traffic) if item[0] == "rss"]
    early, just_before = rss_index[2], rss_index[2 * 12 - 1]  # with round 1; before round 12
    a = _fuse_in_order(traffic, make_fuser()[0], {early: refit})
    b, counters = make_fuser()
    b = _fuse_in_order(traffic, b, {just_before: refit})
    assert _key(a) == _key(b) and counters["models_late"] == 0
    never = _key(_fuse_in_order(traffic, make_fuser()[0]))
    assert _key(a)[:12] == never[:12] and _key(a)[12:] != never[12:]
    # Arriving after round 12 was fused, it applies from its arrival on, counted.
    late, counters = make_fuser()
    late = _fuse_in_order(traffic, late, {rss_index[2 * 14]: refit})
    assert counters["models_late"] == 1
    assert _key(late)[:14] == never[:14] and _key(late)[14:] != _key(a)[14:]


def test_rounds_before_the_first_model_comes_into_force_are_dropped():
    counters = Counters(cli.COUNTERS)
    first = model(fitted_at_ns=1, valid_from_ns=T0 + 5 * PERIOD)
    fuser = Fuser(SITE, [CART], TrackingSettings(), first, counters)
    estimates = _fuse_in_order(_traffic(rounds=8), fuser)
    # A round's time is the mean of its readings': the two nodes' batches, 3 ms apart.
    assert [e.t_ns for e in estimates] == [T0 + seq * PERIOD + 1_500_000 for seq in (5, 6, 7)]
    assert counters["rounds_before_model"] == 5
    pinned = Fuser(SITE, [CART], TrackingSettings(), first, Counters(), from_start=True)
    assert len(_fuse_in_order(_traffic(rounds=8), pinned)) == 8


def test_stopping_fuses_the_rounds_still_open_or_waiting():
    fuser, _ = make_fuser()
    fuser.attitude_sample(attitude("mn1a", T0 - 10, 0.0), 0.0)
    assert round_of(fuser, 0, [4.0, 3.0]) == []                      # waits for its attitude
    assert fuser.rss(beacon("mn1a", 1, np.array([4.0, 3.0])), 0.0) == []   # open
    assert [e.t_ns for e in fuser.flush()] == [T0, T0 + PERIOD]
    assert fuser.flush() == []


def test_a_one_node_formation_is_never_stale():
    raw = msgspec.to_builtins(SITE)
    raw["formations"] = [{"name": "solo", "nodes": ["mn1a"], "body_offsets": [[0.0, 0.0]]}]
    raw["mobile_nodes"] = [{"name": "mn1a", "address": 0x0211}]
    site = msgspec.convert(raw, Site)
    fuser, counters = make_fuser(site=site, formations=site.formations)
    payload = msgspec.structs.replace(msgspec.msgpack.decode(beacon("mn1a", 0, np.array([4.0, 3.0])),
                                                             type=RssBatch), formation="solo")
    [estimate] = fuser.rss(encode(payload), 0.0)
    assert not estimate.attitude_stale and counters["attitude_stale"] == 0


def test_batches_of_a_round_already_fused_are_dropped_and_counted():
    fuser, counters = make_fuser()
    round_of(fuser, 5, [4.0, 3.0])
    late = [beacon("mn1a", 4, np.array([4.0, 3.0])), beacon("mn1b", 5, np.array([4.0, 3.0]))]
    assert [fuser.rss(payload, 0.0) for payload in late] == [[], []]
    readings = sum(len(decode(RssBatch, payload).rn) for payload in late)
    assert counters["late_readings"] == readings > 0 and counters["dropped_late"] == 0


def test_a_newer_round_stamped_before_the_last_two_updates_is_dropped():
    fuser, counters = make_fuser()
    round_of(fuser, 4, [4.0, 3.0])
    round_of(fuser, 5, [4.0, 3.0])
    earlier = T0 + 3 * PERIOD  # the gateway's clock stepped back
    for node in CART.nodes:
        assert fuser.rss(beacon(node, 6, np.array([4.0, 3.0]), t_ns=earlier), 0.0) == []
    assert counters["dropped_late"] == 1 and counters["epochs"] == 3
    assert counters["rolled_back"] == 0


def test_a_diverged_track_is_counted_not_published_and_restarts():
    fuser, counters = make_fuser()
    assert round_of(fuser, 0, [4.0, 3.0])
    # No validated model can drive the EKF to NaN any more; poison its state directly.
    fuser.formations["cart1"].tracker.engine.x[0, 0] = np.nan
    assert round_of(fuser, 1, [4.0, 3.0]) == []
    assert counters["diverged"] == 1 and counters["estimates"] == 0
    [estimate] = round_of(fuser, 2, [4.0, 3.0])
    assert np.linalg.norm(np.array(estimate.position) - [4.0, 3.0]) < 0.5
    assert counters["diverged"] == 1


def test_one_round_stamped_far_in_the_future_does_not_freeze_the_formation():
    fuser, counters = make_fuser()
    round_of(fuser, 0, [4.0, 3.0])
    for node in CART.nodes:
        assert fuser.rss(beacon(node, 1, np.array([4.0, 3.0]), t_ns=T0 + 10**15), 0.0) == []
    later = [round_of(fuser, seq, [4.0, 3.0]) for seq in range(2, 6)]
    assert all(len(estimates) == 1 for estimates in later)
    assert counters["future_timestamp"] == 1 and counters["dropped_late"] == 0


def test_an_incomplete_round_is_fused_after_the_idle_timeout():
    fuser, counters = make_fuser(TrackingSettings(epoch_timeout=0.25))
    assert fuser.rss(beacon("mn1a", 0, np.array([4.0, 3.0])), now=10.0) == []
    assert fuser.release_due(10.2) == []
    [estimate] = fuser.release_due(10.3)
    assert estimate.readings_used == len(RN)
    assert counters["partial_epochs"] == 1
    assert fuser.release_due(11.0) == []


def test_malformed_payloads_are_counted_and_never_reach_the_filter():
    fuser, counters = make_fuser()
    good = msgspec.msgpack.decode(beacon("mn1a", 0, np.array([4.0, 3.0])))
    nan = dict(good, rss_dbm=[float("nan")] + good["rss_dbm"][1:])
    ragged = dict(good, rn=good["rn"][:-1])
    for payload in (b"\xc1garbage", b"", msgspec.msgpack.encode(nan),
                    msgspec.msgpack.encode(ragged), msgspec.msgpack.encode({"t_ns": 1})):
        assert fuser.rss(payload, 0.0) == []
    fuser.attitude_sample(b"\x93\x01", 0.0)
    assert counters["malformed"] == 6 and counters["epochs"] == 0
    assert len(round_of(fuser, 1, [4.0, 3.0])) == 1


def test_batches_of_formations_it_does_not_run_are_dropped():
    fuser, counters = make_fuser()
    other = msgspec.structs.replace(msgspec.msgpack.decode(beacon("mn1a", 0, np.array([4.0, 3.0])),
                                                           type=RssBatch), formation="cart2")
    assert fuser.rss(encode(other), 0.0) == []
    fuser.attitude_sample(encode(AttitudeSample(t_ns=T0, formation="cart2", node="mn2a",
                                                roll=0.0, pitch=0.0, yaw=0.0)), 0.0)
    assert counters["unknown_formation"] == 2


def test_a_round_without_a_usable_reading_and_a_formation_handed_over_are_counted():
    fuser, counters = make_fuser()
    for node in CART.nodes:  # every reading of an RN the site does not have: nothing to fuse
        forged = msgspec.structs.replace(
            msgspec.msgpack.decode(beacon(node, 0, np.array([4.0, 3.0])), type=RssBatch),
            rn=[f"nowhere{j}" for j in range(len(RN))])
        assert fuser.rss(encode(forged), 0.0) == []
    assert counters["silent_epochs"] == 1 and counters["unknown_rn"] == 2 * len(RN)
    assert len(round_of(fuser, 1, [4.0, 3.0])) == 1
    fuser.drop("cart1")  # another fuser owns it now
    assert counters["handed_over"] == 1
    assert round_of(fuser, 2, [4.0, 3.0]) == [] and counters["unknown_formation"] == 2


def test_a_newer_model_replaces_the_current_one_and_an_older_does_not():
    counters = Counters()
    current = CurrentModel(counters, clock=lambda: 100)  # these models' times are plausible
    assert current.offer(encode(model(fitted_at_ns=10))) is not None
    assert current.offer(encode(model(A=-30.0, fitted_at_ns=5))) is None
    assert current.offer(encode(model(A=-30.0, fitted_at_ns=10))) is None
    assert current.model.A == PAPER_LOG.A
    assert current.offer(encode(model(A=-30.0, fitted_at_ns=11))).A == -30.0
    assert current.offer(b"not msgpack") is None
    assert counters["models"] == 2 and counters["models_not_newer"] == 2
    assert counters["malformed"] == 1


def test_a_pinned_model_ignores_the_network():
    counters = Counters()
    current = CurrentModel(counters, pinned=model(fitted_at_ns=1))
    assert current.offer(encode(model(A=-30.0, fitted_at_ns=99))) is None
    assert current.model.A == PAPER_LOG.A and counters["models_ignored"] == 1


def test_a_model_switch_changes_the_measurement_from_the_next_update():
    # Readings from a model 6 dB weaker than the fuser's: the host seems further from every RN.
    weaker = type(PAPER_LOG)(A=PAPER_LOG.A - 6.0, n=PAPER_LOG.n, sigma=PAPER_LOG.sigma)
    host = np.array([12.0, 2.5])
    stale, _ = make_fuser()
    switched, _ = make_fuser()
    switched.add_model(model(A=weaker.A, fitted_at_ns=2))

    def track(fuser):
        for seq in range(40):
            estimates = []
            for node in CART.nodes:
                estimates += fuser.rss(beacon(node, seq, host, path_loss=weaker), 0.0)
        return np.array(estimates[0].position)

    assert np.linalg.norm(track(switched) - host) < 0.05
    assert np.linalg.norm(track(stale) - host) > 0.5


def test_model_offsets_apply_per_rn():
    # An RN whose radio reads 10 dB hot: known to the model, the track ends on the carrier;
    # unknown, it is pulled metres towards that RN.
    host = np.array([20.0, 2.0])

    def track(rx_offsets):
        fuser, _ = make_fuser()
        fuser.add_model(model(fitted_at_ns=2, rx_offsets=rx_offsets))
        for seq in range(100):
            estimates = []
            for node in CART.nodes:
                batch = msgspec.msgpack.decode(beacon(node, seq, host), type=RssBatch)
                hot = [r + 10.0 if rn == "rn05" else r for rn, r in zip(batch.rn, batch.rss_dbm)]
                estimates += fuser.rss(encode(msgspec.structs.replace(batch, rss_dbm=hot)), 0.0)
        return np.linalg.norm(np.subtract(estimates[0].position, host))

    assert track({"rn05": 10.0}) < 0.05
    assert track({}) > 1.0


def test_settings_file_is_strict_and_flags_override_it(tmp_path):
    path = tmp_path / "fuse.toml"
    path.write_text('q = 0.1\nrobust = "gate"\n')
    settings = load_settings(path, {"q": 0.2, "robust": None})
    assert settings.q == 0.2 and settings.robust == "gate"
    path.write_text("qq = 0.1\n")
    with pytest.raises(ConfigError, match=r"fuse.toml.*qq"):
        load_settings(path, {})
    path.write_text('robust = "median"\n')
    with pytest.raises(ConfigError, match=r"robust"):
        load_settings(path, {})
    with pytest.raises(ConfigError, match=r"--q"):
        load_settings(None, {"q": -1.0})


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_config_reads_a_model_file_in_the_calibration_state_format(tmp_path):
    path = tmp_path / "model.json"
    path.write_text(format_model(model(A=-40.0, rx_offsets={"rn01": 1.5})) + "\n")
    config = cli.build_config(args("--model", str(path), "--formation", "cart2"))
    assert config.model.A == -40.0 and config.model.rx_offsets == {"rn01": 1.5}
    assert config.formations == ("cart2",)
    assert cli.build_config(args()).formations == tuple(f.name for f in SITE.formations)


@pytest.mark.parametrize("argv, message", [
    (("--formation", "cart9"), "cart9"),
    (("--max-attitude-age", "-1"), "max_attitude_age"),
])
def test_bad_options_are_config_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        cli.build_config(args(*argv))


def test_a_malformed_model_file_is_a_config_error(tmp_path):
    path = tmp_path / "model.json"
    path.write_text('{"kind": "log", "A": -40}')
    with pytest.raises(ConfigError, match="model.json"):
        cli.build_config(args("--model", str(path)))


def test_inputs_stamped_far_from_the_receivers_clock_are_dropped_before_any_round():
    """Issue 9, defect 1: one batch with the next beacon_seq ten years ahead, and one attitude
    sample as far ahead, against a fuser whose clock reads the traffic's time."""
    counters = Counters(cli.COUNTERS)
    now = [T0]
    fuser = Fuser(SITE, [CART], TrackingSettings(), model(), counters, clock=lambda: now[0])
    assert round_of(fuser, 0, [4.0, 3.0])
    decade = 10 * 365 * 24 * 3600 * 10**9
    for node in CART.nodes:
        assert fuser.rss(beacon(node, 1, np.array([4.0, 3.0]), t_ns=T0 + decade), 0.0) == []
    assert fuser.attitude_sample(attitude(CART.nodes[0], T0 + decade, 0.0), 0.0) == []
    assert fuser.clock_ns is None  # the attitude clock never saw it
    ancient = beacon(CART.nodes[0], 2, np.array([4.0, 3.0]), t_ns=T0 - 2 * decade // 10 * 5)
    assert fuser.rss(ancient, 0.0) == []
    assert counters["ahead_of_clock"] == 3 and counters["behind_clock"] == 1
    for seq in range(2, 6):
        now[0] = T0 + seq * PERIOD
        assert len(round_of(fuser, seq, [4.0, 3.0])) == 1
    assert counters["future_timestamp"] == 0 and counters["late_readings"] == 0


def test_fusing_leaves_no_cyclic_garbage_so_the_fuser_may_postpone_full_collections():
    """shared/full_collections.py rests on this: the fuser's data hold no reference cycles, so
    refcounting frees what fusing leaves behind and a full collection finds nothing (measured
    live: 0 objects in every automatic full collection at 500 formations). Rounds with attitude,
    a jump of the carrier and a malformed payload, with the collector off, after a first run
    (msgspec leaves a small cycle behind once per message type, when it first inspects it)."""
    import gc

    fuser, counters = make_fuser()
    host = np.array([4.0, 3.0])

    def rounds(first: int) -> list:
        estimates = []
        for seq in range(first, first + 60):
            t_ns = T0 + seq * PERIOD
            for node in CART.nodes:
                estimates += fuser.attitude_sample(attitude(node, t_ns, 0.1), 0.0)
            estimates += round_of(fuser, seq, host if seq < first + 40 else host + 6.0, yaw=0.1)
        return estimates

    rounds(0)
    gc.collect()
    gc.disable()
    try:
        published = len(rounds(60))  # a fuser keeps nothing of what it published
        fuser.rss(b"\x92 not a batch", 0.0)
        left = gc.collect()
    finally:
        gc.enable()
    assert published == 60 and counters["epochs"] == 120 and counters["malformed"] == 1
    assert left == 0
