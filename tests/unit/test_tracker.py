"""shared/tracking/ (assembler, attitude, formation, links): epoch assembly, attitude lookups, the per-formation tracker and the joint
link update between formations."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from cofuse.shared import ekf, pathloss
from cofuse.shared.ekf import FilterSettings, RobustUpdate, RssMeasurementModel
from cofuse.shared.geometry import FloorOutline
from cofuse.shared.messages import Estimate, PathLossModelMsg, RssBatch, decode, encode
from cofuse.shared.tracking.assembler import Epoch, EpochAssembler
from cofuse.shared.tracking.attitude import AttitudeBuffer
from cofuse.shared.tracking.formation import (
    MAX_FORWARD_STEP_NS,
    FormationTracker,
    StartSettings,
    step_many,
)
from cofuse.shared.tracking.links import joint_link_update
from cofuse.shared.tracking.measurement import (
    SlantRangeMeasurementModel,
    model_for_formation,
)
from cofuse.shared.tracking.rounds import GroupingSettings, seq_newer
from cofuse.shared.tracking.schedule import ModelSchedule

RN = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]])
RN_NAMES = ("r0", "r1", "r2", "r3")
MODEL = pathloss.LogDistance(A=-40.0, n=2.0, sigma=2.0)


def batch(node: str, seq: int, t: int, rss: dict[str, float], formation: str = "f") -> RssBatch:
    return RssBatch(t_ns=t, gateway="g", formation=formation, node=node, beacon_seq=seq,
                    rn=list(rss), rss_dbm=list(rss.values()))


def readings(host: np.ndarray, offsets: np.ndarray, rng=None, sigma: float = 0.0) -> np.ndarray:
    d = np.linalg.norm(host + offsets[:, None, :] - RN[None], axis=-1)
    z = MODEL.mean_rss(d)
    return z if rng is None else z + rng.normal(0.0, sigma, z.shape)


def epoch(t: int, z: np.ndarray, attitude=None, formation: str = "f") -> Epoch:
    return Epoch(formation, t, 0, z, attitude, attitude is None, -1)


# ---------------------------------------------------------------------------------- assembly


def test_seq_newer_wraps_modulo_2_16():
    assert seq_newer(1, 0) and not seq_newer(0, 1) and not seq_newer(5, 5)
    assert seq_newer(0, 65535) and seq_newer(10, 65530) and not seq_newer(65530, 10)


def test_a_round_is_emitted_when_every_node_reported():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    assert assembler.add(batch("a", 7, 100, {"r0": -50.0, "r2": -60.0})) == []
    (out,) = assembler.add(batch("b", 7, 130, {"r1": -55.0}))
    assert out.beacon_seq == 7 and out.t_ns == 110      # the mean of its readings' times
    expected = np.full((2, 4), np.nan)
    expected[0, 0], expected[0, 2], expected[1, 1] = -50.0, -60.0, -55.0
    np.testing.assert_array_equal(out.z, expected)
    assert out.attitude is None and out.attitude_stale and out.attitude_age_ns == -1
    assert assembler.flush() == []


MS = 1_000_000
"""Coordinator rounds 100 ms apart, as at 10 Hz: the grouping compares batch times with
ROUND_SPREAD_NS."""


def test_a_newer_round_emits_the_open_one_incomplete_and_late_batches_are_dropped():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    assembler.add(batch("a", 65535, 100 * MS, {"r0": -50.0}))
    (partial,) = assembler.add(batch("a", 0, 200 * MS, {"r0": -51.0}))   # seq wrapped: newer
    assert partial.beacon_seq == 65535 and np.isnan(partial.z[1]).all()
    # b's batch of the first round, stamped with it: its round is gone.
    assert assembler.add(batch("b", 65535, 110 * MS, {"r0": -52.0})) == []
    assert assembler.add(batch("a", 0, 220 * MS, {"r0": -49.0, "r1": -53.0})) == []  # a again
    (last,) = assembler.flush()
    # a's two readings of r0 in round 0 are averaged, not dropped.
    assert last.beacon_seq == 0 and last.z[0, 0] == -50.0 and last.z[0, 1] == -53.0
    assert last.count[0, 0] == 2 and last.t_ns == (200 + 220 + 220) * MS // 3
    r = assembler.round_counters
    assert (r.late, r.combined, r.partial_rounds, r.readings) == (1, 1, 2, 4)
    assert assembler.add(batch("b", 0, 210 * MS, {"r0": -50.0})) == []    # emitted round: late
    assert assembler.round_counters.late == 2


def test_a_sequence_that_restarts_or_jumps_starts_a_new_round_at_once():
    assembler = EpochAssembler("f", ["a"], RN_NAMES)
    assert len(assembler.add(batch("a", 5100, 100 * MS, {"r0": -50.0}))) == 1
    # The node rebooted: its counter restarts at 0 while time goes on.
    (restarted,) = assembler.add(batch("a", 0, 200 * MS, {"r0": -51.0}))
    assert restarted.beacon_seq == 0 and restarted.t_ns == 200 * MS
    # A forged jump far ahead, then genuine traffic again: every genuine round still fuses.
    assert len(assembler.add(batch("a", 30000, 250 * MS, {"r0": -90.0}))) == 1
    (genuine,) = assembler.add(batch("a", 1, 300 * MS, {"r0": -52.0}))
    assert genuine.beacon_seq == 1 and genuine.z[0, 0] == -52.0
    assert assembler.round_counters.sequence_restarts == 2 and assembler.round_counters.late == 0


def rounds_of(assembler: EpochAssembler, counters: dict[str, int], k: range) -> list:
    """Rounds k of a two-node formation whose nodes count from `counters` (seq = counter + k),
    every 100 ms, the nodes' batches 1 ms apart in alternating order."""
    out = []
    for i in k:
        nodes = ["a", "b"] if i % 2 == 0 else ["b", "a"]
        for j, node in enumerate(nodes):
            out += assembler.add(batch(node, (counters[node] + i) % 65536, (100 * i + j) * MS,
                                       {"r0": -50.0 - i, "r1": -60.0 - i}))
    return out


def test_nodes_whose_counters_never_matched_are_grouped_by_time_from_the_first_round():
    # Powered up at different times: a counts from 100, b from 5000.
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    out = rounds_of(assembler, {"a": 100, "b": 5000}, range(6))
    assert [e.t_ns for e in out] == [(100 * i * 2 + 1) * MS // 2 for i in range(6)]
    assert all(e.count.sum() == 4 for e in out)          # both nodes in every round
    r = assembler.round_counters
    assert (r.late, r.partial_rounds, r.sequence_restarts) == (0, 0, 0)


def test_one_node_rebooting_alone_keeps_both_nodes_in_every_round():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    out = rounds_of(assembler, {"a": 5000, "b": 5000}, range(5))
    # b reboots before round 5: its counter starts again at 0, a's goes on.
    out += rounds_of(assembler, {"a": 5000, "b": -5}, range(5, 12))
    assert len(out) == 12 and all(e.count.sum() == 4 for e in out)
    r = assembler.round_counters
    assert (r.late, r.partial_rounds) == (0, 0) and r.sequence_restarts >= 1  # counted


def test_a_node_counter_that_jumps_alone_costs_at_most_its_round():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    out = rounds_of(assembler, {"a": 7, "b": 7}, range(4))
    out += rounds_of(assembler, {"a": 7 + 30000, "b": 7}, range(4, 5))   # a's counter jumps
    out += rounds_of(assembler, {"a": 7, "b": 7}, range(5, 10))          # and comes back
    assert [e.t_ns for e in out] == [(100 * i * 2 + 1) * MS // 2 for i in range(10)]
    assert all(e.count.sum() == 4 for e in out)


def test_a_batch_stamped_further_from_its_round_than_the_spread_starts_one_of_its_own():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    assert assembler.add(batch("a", 7, 100 * MS, {"r0": -50.0})) == []
    # 70 ms later, more than ROUND_SPREAD_NS: two partial rounds, not one round at a mean time
    # between two beacons (a counter mapped one round off is mapped right again this way).
    (first,) = assembler.add(batch("b", 7, 170 * MS, {"r1": -55.0}))
    (second,) = assembler.flush()
    assert (first.t_ns, second.t_ns) == (100 * MS, 170 * MS)
    r = assembler.round_counters
    assert r.partial_rounds == 2 and r.sequence_restarts == 1 and r.late == 0


def test_an_open_round_stamped_ahead_is_dropped_by_the_next_genuine_batch():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    out = rounds_of(assembler, {"a": 7, "b": 7}, range(3))
    # After round 2, one batch of b with a later round's seq, stamped 1.5 s ahead.
    out += assembler.add(batch("b", 7 + 5, 1_700 * MS, {"r0": -90.0}))
    out += rounds_of(assembler, {"a": 7, "b": 7}, range(3, 8))
    out += assembler.flush()
    assert [e.t_ns for e in out] == [(100 * i * 2 + 1) * MS // 2 for i in range(8)]
    assert all(e.count.sum() == 4 for e in out)
    r = assembler.round_counters
    assert r.late == 1 and r.sequence_restarts >= 1


def test_a_closed_round_stamped_ahead_does_not_make_the_next_rounds_late():
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES)
    out = rounds_of(assembler, {"a": 7, "b": 7}, range(3))
    assembler.add(batch("b", 7 + 3, 1_700 * MS, {"r0": -90.0}))  # the next round's seq, ahead
    (ahead,) = assembler.close()                  # the live fuser's idle timeout closed it
    assert ahead.t_ns == 1_700 * MS
    out += rounds_of(assembler, {"a": 7, "b": 7}, range(3, 8))
    assert [e.t_ns for e in out] == [(100 * i * 2 + 1) * MS // 2 for i in range(8)]
    assert all(e.count.sum() == 4 for e in out)


def test_rounds_wait_for_their_attitude_in_time_order():
    # A round stamped ahead waits for attitude at its own time; the genuine rounds closed after
    # it are released as their own attitude comes, not held behind it.
    buffer = AttitudeBuffer(max_age_ns=500 * MS)
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES, buffer)

    def attitude_until(k: int) -> list:
        for node in ("a", "b"):
            buffer.add(node, 100 * k * MS, 0.0, 0.0, 0.0)
        return assembler.release(100 * k * MS)

    out = []
    for k in range(3):
        out += rounds_of(assembler, {"a": 7, "b": 7}, range(k, k + 1)) + attitude_until(k + 1)
    assembler.add(batch("b", 7 + 3, 1_700 * MS, {"r0": -90.0}))
    assembler.close()
    for k in range(3, 8):
        out += rounds_of(assembler, {"a": 7, "b": 7}, range(k, k + 1)) + attitude_until(k + 1)
    assert [e.t_ns for e in out] == [(100 * i * 2 + 1) * MS // 2 for i in range(8)]
    assert assembler.held == 1 and assembler.oldest_held_ns == 1_700 * MS


def test_readings_without_a_round_are_grouped_in_windows_of_message_time():
    assembler = EpochAssembler("f", ["a"], RN_NAMES, grouping=GroupingSettings(
        "auto", window_ns=1000, lateness_ns=200))
    def one(t, rn, rss):
        return RssBatch(t_ns=t, gateway="g", formation="f", node="a", rn=[rn], rss_dbm=[rss])
    assert assembler.add(one(100, "r0", -50.0)) == []
    assert assembler.add(one(900, "r1", -60.0)) == []
    assert assembler.add(one(1100, "r0", -54.0)) == []      # next window; the first still waits
    assert assembler.add(one(950, "r0", -52.0)) == []       # delayed, within the lateness
    (first,) = assembler.add(one(1250, "r2", -70.0))         # clock past 1000 + 200
    assert first.beacon_seq is None and first.t_ns == (100 + 900 + 950) // 3
    assert first.z[0, 0] == -51.0 and first.count[0, 0] == 2 and first.z[0, 1] == -60.0
    assert assembler.add(one(990, "r3", -65.0)) == []       # its window is closed: late
    (second,) = assembler.flush()
    assert second.readings == 2 and assembler.round_counters.late == 1


def test_unknown_names_and_bad_readings_are_counted_not_fused():
    assembler = EpochAssembler("f", ["a"], RN_NAMES)
    assert assembler.add(batch("zz", 1, 1, {"r0": -50.0})) == []
    assert assembler.add(batch("a", 1, 1, {"r0": -50.0}, formation="other")) == []
    # A batch that never went through message validation (the assembler reads any object with
    # RssBatch's fields).
    bad = SimpleNamespace(t_ns=2, formation="f", node="a", beacon_seq=2,
                          rn=["r0", "rX", "r1", "r2"], rss_dbm=[-50.0, -50.0, float("nan"), 3.0],
                          reading_times=lambda: [2] * 4)
    (out,) = assembler.add(bad)
    assert out.z[0, 0] == -50.0 and np.isnan(out.z[0, 1:]).all()
    c = assembler.counters
    assert (c.unknown_node, c.unknown_rn, c.bad_reading) == (2, 1, 2)


# ---------------------------------------------------------------------------------- attitude


def test_attitude_nearest_in_time_within_the_maximum_age():
    buffer = AttitudeBuffer(max_age_ns=100, capacity=3)
    buffer.add("a", 1000, 0.0, 0.0, 1.0)
    buffer.add("a", 800, 0.0, 0.0, 0.5)       # out of order
    buffer.add("a", 1200, 0.0, 0.0, 2.0)
    assert buffer.nearest("a", 1090)[0][2] == 1.0
    assert buffer.nearest("a", 1100) == (pytest.approx(np.array([0, 0, 1.0])), 100)  # tie: earlier
    assert buffer.nearest("a", 1500) is None and buffer.nearest("b", 1000) is None
    buffer.add("a", 1300, 0.0, 0.0, 3.0)      # capacity 3: 800 is dropped
    assert buffer.nearest("a", 790) is None
    buffer.add("a", 1400, float("nan"), 0.0, 0.0)
    assert buffer.rejected == 1


def test_attitude_kept_for_the_lag_behind_the_newest_sample_only():
    """A round lagging a node's newest sample by up to `lag_ns` finds what a buffer that keeps
    everything finds; older samples are dropped, so a slow IMU does not fill the capacity."""
    pruned = AttitudeBuffer(max_age_ns=100, lag_ns=1000)
    everything = AttitudeBuffer(max_age_ns=100, lag_ns=None)
    for t in list(range(0, 5000, 100)) + [4550, 30]:          # two out of order
        for buffer in (pruned, everything):
            buffer.add("a", t, 0.0, 0.0, t / 1000)
    for t in range(4900 - 1000, 5000, 7):
        assert pruned.nearest_value("a", t) == everything.nearest_value("a", t), t
    kept = pruned._samples["a"][0]
    assert kept[-1] == 4900 and kept[0] >= 4900 - 1100 - 1100 // 4
    assert len(kept) < len(everything._samples["a"][0]) / 2
    assert pruned.nearest_value("a", 2000) is None             # too far behind: stale
    assert pruned.has_sample_from("a", 4900) and not pruned.has_sample_from("a", 4901)


def test_the_carrier_attitude_rule():
    buffer = AttitudeBuffer(max_age_ns=50)
    assembler = EpochAssembler("f", ["a", "b"], RN_NAMES, buffer)
    buffer.add("b", 100, 0.1, 0.2, 0.3)                 # b's IMU is near the first round
    buffer.add("a", 1000, 0.0, 0.0, 1.5)
    assert assembler.add(batch("a", 1, 110, {"r0": -50.0})) + \
        assembler.add(batch("b", 1, 120, {"r0": -50.0})) == []
    assert assembler.held == 1                          # round time 115; b reported at 100
    assert assembler.release(clock_ns=165) == []        # a sample of b at 165 would be fresh
    (e1,) = assembler.release(clock_ns=166)
    np.testing.assert_array_equal(e1.attitude, [[0.1, 0.2, 0.3]] * 2)   # b stands in for a
    assert not e1.attitude_stale and e1.attitude_age_ns == 15
    assembler.add(batch("a", 2, 500, {"r0": -50.0}))
    assert assembler.add(batch("b", 2, 500, {"r0": -50.0})) == []
    (e2,) = assembler.release(clock_ns=551)
    assert e2.attitude_stale and e2.carrier_attitude.tolist() == [0.1, 0.2, 0.3]  # last known
    assembler.add(batch("a", 3, 1010, {"r0": -50.0}))
    assert assembler.add(batch("b", 3, 1010, {"r0": -50.0})) == []
    buffer.add("a", 1100, 0.0, 0.0, 2.5)                # both not fresh, but now every
    buffer.add("b", 1100, 0.4, 0.5, 0.6)                # node's bracket is known
    (e3,) = assembler.release()
    np.testing.assert_array_equal(e3.attitude, [[0.0, 0.0, 1.5]] * 2)  # the host's own sample
    never = EpochAssembler("g", ["c", "d"], RN_NAMES, AttitudeBuffer())
    fresh = EpochAssembler("h", ["e"], RN_NAMES, buffer)
    assert never.add(batch("c", 1, 1, {"r0": -50.0}, "g")) == []
    (e4,) = never.flush()
    assert e4.attitude is None and e4.carrier_attitude.tolist() == [0.0, 0.0, 0.0]
    assert fresh.flush() == []


def test_a_round_takes_the_nearer_of_the_samples_bracketing_it_whatever_the_arrival_order():
    """Two IMUs (a sample every 20 ns, phases apart) and the RSS batches, each stream arriving in
    its own order but delayed by up to 30 ns at random — as separate subscriptions interleave in
    a live fuser — give the epochs of the merged time order that `cofuse track` reads."""
    rng = np.random.default_rng(5)
    nodes = ("a", "b")
    samples = [("att", n, t, float(rng.normal(0, 0.2)))
               for k, n in enumerate(nodes) for t in range(3 + 11 * k, 2000, 20)]
    batches = [("rss", batch(n, seq, 100 * seq + 30 + 5 * i, {"r0": -50.0 - seq}))
               for seq in range(1, 18) for i, n in enumerate(nodes)]

    def t_of(item) -> int:
        return item[2] if item[0] == "att" else item[1].t_ns

    def fuse(arrivals) -> list[tuple]:
        buffer = AttitudeBuffer(max_age_ns=100)
        assembler = EpochAssembler("f", nodes, RN_NAMES, buffer)
        out, clock = [], 0
        for item in arrivals:
            clock = max(clock, t_of(item))
            if item[0] == "att":
                buffer.add(item[1], item[2], 0.0, 0.0, item[3])
                out += assembler.release(clock)
            else:
                out += assembler.add(item[1])
        out += assembler.flush()
        return [(e.t_ns, e.attitude.tobytes(), e.attitude_stale, e.attitude_age_ns) for e in out]

    in_time_order = sorted(samples + batches, key=lambda item: (t_of(item), item[0] == "rss"))
    offline = fuse(in_time_order)
    assert len(offline) == 17 and not any(stale for _, _, stale, _ in offline)
    # Round 1 is at t = (130 + 135) // 2 = 132: a's samples at 123 and 143 bracket it, b's at
    # 114 and 134.
    assert offline[0][0] == 132 and offline[0][3] == 132 - 123   # the host's, the nearer one
    for seed in range(20):
        delays = np.random.default_rng(seed)
        arrivals = []
        for stream in ([s for s in samples if s[1] == "a"], [s for s in samples if s[1] == "b"],
                       batches):
            arrived = 0.0
            for item in stream:  # one subscription keeps its own order
                arrived = max(arrived, t_of(item) + delays.uniform(0, 30))
                arrivals.append((arrived, item))
        arrivals.sort(key=lambda pair: pair[0])
        assert fuse([item for _, item in arrivals]) == offline


# ---------------------------------------------------------------------------------- models


def test_the_model_schedule_switches_at_each_start_and_forgets_what_no_round_can_use():
    def fit(A: float, t: int, valid_from: int | None) -> PathLossModelMsg:
        return PathLossModelMsg(t_ns=t, kind="log", A=A, n=2.0, sigma=3.0, n_samples=1,
                                residual_sigma=3.0, fitted_at_ns=t, valid_from_ns=valid_from)

    old, first, refit = fit(-40.0, 5, None), fit(-41.0, 100, 1100), fit(-42.0, 2000, 3000)
    assert old.in_force_from_ns == 5 and first.in_force_from_ns == 1100
    schedule = ModelSchedule()
    assert schedule.at(10**18) is None
    for model in (first, refit):
        schedule.add(model, model.in_force_from_ns)
    assert schedule.at(1099) is None and schedule.at(1100) is first
    assert schedule.at(2999) is first and schedule.at(3000) is refit
    schedule.forget_before(2500)
    assert len(schedule) == 2
    schedule.forget_before(3000)
    assert len(schedule) == 1 and schedule.at(3000) is refit
    # Added later, a model scheduled to start earlier wins from its start on.
    schedule.add(old, 0)
    assert schedule.at(3000) is old


def test_use_model_switches_the_tracker_only_for_another_model():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    message = PathLossModelMsg(t_ns=0, kind="log", A=-30.0, n=2.0, sigma=2.0, n_samples=1,
                               residual_sigma=2.0, fitted_at_ns=0, rx_offsets={"r1": 2.0})
    tracker.use_model(message, RN_NAMES, ["a"])
    measurement = tracker.measurement
    assert tracker.model is message and measurement.path_loss.A == -30.0
    np.testing.assert_array_equal(measurement.bias, [[0.0, 2.0, 0.0, 0.0]])
    tracker.use_model(message, RN_NAMES, ["a"])
    assert tracker.measurement is measurement


# ---------------------------------------------------------------------------------- tracker


def settings(**kw) -> FilterSettings:
    return FilterSettings(D=2, q=kw.pop("q", 0.05), **kw)


def walk(tracker: FormationTracker, offsets: np.ndarray, n: int, seed: int = 3,
         attitude=None) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        host = np.array([2.0 + 0.05 * k, 3.0])
        out.append(tracker.step(epoch(k * 100_000_000, readings(host, offsets, rng, 2.0),
                                      attitude)))
    return out


def test_the_tracker_follows_a_moving_formation_to_sub_metre():
    offsets = np.array([[0.0, 0.0], [0.0, -0.5]])
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    estimates = walk(tracker, offsets, 80)
    final = estimates[-1]
    assert np.linalg.norm(final.position - [2.0 + 0.05 * 79, 3.0]) < 0.5
    assert final.used == 8 and final.rejected == 0 and np.isfinite(final.nis)
    np.testing.assert_allclose(final.node_positions[1] - final.node_positions[0], [0.0, -0.5])
    assert tracker.counters.epochs == 80
    message = final.to_message(["a", "b"])
    assert decode(Estimate, encode(message)) == message
    assert message.covariance_dim == 4 and len(message.covariance) == 16


def test_the_same_epochs_give_bit_identical_estimates():
    offsets = np.array([[0.0, 0.0], [0.3, 0.0]])
    a = walk(FormationTracker(settings(robust=RobustUpdate("huber")), RN, offsets, MODEL), offsets, 40)
    b = walk(FormationTracker(settings(robust=RobustUpdate("huber")), RN, offsets, MODEL), offsets, 40)
    for x, y in zip(a, b):
        assert x.position.tobytes() == y.position.tobytes()
        assert x.covariance.tobytes() == y.covariance.tobytes()


def test_the_attitude_turns_the_offsets():
    offsets = np.array([[0.0, 0.0], [0.0, -0.5]])
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    yaw = np.array([[0.0, 0.0, np.pi / 2]] * 2)
    est = tracker.step(epoch(0, readings(np.array([3.0, 3.0]), np.array([[0, 0], [0.5, 0]])), yaw))
    np.testing.assert_allclose(est.node_positions[1] - est.node_positions[0], [0.5, 0.0],
                               atol=1e-12)


def test_old_and_silent_epochs_are_counted_and_change_nothing():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker.step(epoch(1_000, z))
    tracker.step(epoch(1_500, z))
    x = tracker.engine.x.copy()
    assert tracker.step(epoch(999, z)) is None          # older than the last two updates
    assert tracker.step(epoch(2_000, np.full((1, 4), np.nan))) is None
    np.testing.assert_array_equal(tracker.engine.x, x)
    assert (tracker.counters.dropped_old, tracker.counters.silent) == (1, 1)
    assert tracker.counters.rolled_back == 0


S_NS = 1_000_000_000


def host_at(t_ns: int) -> np.ndarray:
    return np.array([2.0 + 0.5 * t_ns / S_NS, 3.0])


def walking(tracker: FormationTracker, times, through=FormationTracker.step) -> list:
    offsets = np.zeros((1, 2))
    return [through(tracker, epoch(t, readings(host_at(t), offsets))) for t in times]


def test_one_epoch_stamped_ahead_is_undone_by_the_next_and_the_rest_fuse():
    offsets = np.zeros((1, 2))
    clean = FormationTracker(settings(), RN, offsets, MODEL)
    genuine = [k * S_NS // 10 for k in range(20)]
    expected = walking(clean, genuine)
    for ahead in (S_NS, 30 * S_NS):  # a second ahead; 30 s ahead (a restart, offline)
        tracker = FormationTracker(settings(), RN, offsets, MODEL)
        got = walking(tracker, genuine[:10])
        # Forged: 10 m away, stamped `ahead` of the stream.
        forged = tracker.step(epoch(genuine[9] + ahead, readings(np.array([12.0, 5.0]),
                                                                 offsets)))
        assert forged is not None
        got += walking(tracker, genuine[10:])
        assert [e.t_ns for e in got] == genuine, ahead
        assert got[10].start == "rolled_back" and all(e.start == "" for e in got[11:])
        # The undone update left nothing behind: the track is the clean one, bit for bit.
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a.position, b.position)
            np.testing.assert_array_equal(a.covariance, b.covariance)
        c = tracker.counters
        assert (c.rolled_back, c.dropped_old) == (1, 0)
        assert c.restarts == (1 if ahead > tracker.restart_after_ns else 0)


def test_step_many_undoes_an_epoch_stamped_ahead_as_step_does():
    offsets = np.zeros((1, 2))
    times = [k * S_NS // 10 for k in range(6)]
    times = times[:3] + [times[2] + 2 * S_NS] + times[3:]
    alone = FormationTracker(settings(), RN, offsets, MODEL)
    stacked = FormationTracker(settings(), RN, offsets, MODEL)
    a = walking(alone, times)
    b = walking(stacked, times, lambda t, e: step_many([(t, e)])[0])
    assert [e.start for e in b] == ["first", "", "", "", "rolled_back", "", ""]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.position, y.position)
        np.testing.assert_array_equal(x.covariance, y.covariance)
    assert stacked.counters.rolled_back == 1


def test_only_the_last_update_is_undone():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    walking(tracker, [0, S_NS // 10, 2 * S_NS // 10])
    walking(tracker, [2 * S_NS, 3 * S_NS])   # two rounds ahead: the first can no longer be undone
    assert walking(tracker, [3 * S_NS // 10]) == [None]
    assert (tracker.counters.rolled_back, tracker.counters.dropped_old) == (0, 1)


def test_variable_time_steps_come_from_the_epochs():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(q=0.5), RN, offsets, MODEL)
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker.step(epoch(0, z))
    reference = ekf.BatchedEngine(settings(q=0.5), RssMeasurementModel(RN, MODEL),
                                  tracker.engine.x.copy(), tracker.engine.P.copy())
    tracker.step(epoch(1_700_000_000, z))
    reference.predict(np.array([1.7]))
    reference.update(z.reshape(1, -1), offsets[None])
    np.testing.assert_array_equal(tracker.engine.x, reference.x)


def test_a_long_silence_restarts_the_track():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL, restart_after_ns=10_000)
    tracker.step(epoch(0, readings(np.array([1.0, 1.0]), offsets)))
    tracker.engine.x[0, 2:] = [50.0, 50.0]                 # a velocity that would fling it away
    est = tracker.step(epoch(20_000, readings(np.array([6.0, 5.0]), offsets)))
    assert tracker.counters.restarts == 1
    assert np.linalg.norm(est.position - [6.0, 5.0]) < 2.0 and abs(est.velocity).max() < 1.0


def test_a_track_resumed_metres_off_is_reinitialised_on_its_inconsistent_innovations():
    # A fuser resumes a formation from the last estimate on the router: a stale or forged one
    # 5 m off, with a tight covariance, and a gate that rejects the readings that disagree with
    # it. The innovations stay beyond the χ² bound, so the track restarts from a fix within the
    # consistency window's judging span; without the monitor it is still metres off then.
    truth, offsets = np.array([2.0, 3.0]), np.zeros((1, 2))

    def run(probability):
        tracker = FormationTracker(settings(robust=RobustUpdate("gate")), RN, offsets, MODEL,
                                   start=StartSettings(consistency_probability=probability))
        assert tracker.resume(0, [7.0, 1.0, 0.0, 0.0], np.diag([0.01] * 4))
        rng = np.random.default_rng(5)
        estimates = [tracker.step(epoch(k * 100_000_000, readings(truth, offsets, rng, 2.0)))
                     for k in range(1, 61)]
        return [np.linalg.norm(e.position - truth) for e in estimates], estimates, tracker

    errors, estimates, tracker = run(0.9999)
    restarts = [k for k, e in enumerate(estimates) if e.start == "inconsistent"]
    assert len(restarts) == 1 and restarts[0] < 20 and tracker.counters.reinitialised == 1
    assert max(errors[restarts[0] + 3:]) < 1.5 and np.mean(errors[restarts[0] + 3:]) < 0.5
    unwatched, _, _ = run(None)
    assert unwatched[restarts[0] + 3] > 2.0


def test_one_epoch_stamped_far_ahead_does_not_freeze_the_track():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker.step(epoch(0, z))
    assert tracker.step(epoch(10**18, z)) is None          # a gateway clock outlier
    later = [tracker.step(epoch(k * 100_000_000, z)) for k in range(1, 6)]
    assert all(e is not None for e in later) and tracker.last_t_ns == 500_000_000
    assert (tracker.counters.future_timestamp, tracker.counters.dropped_old,
            tracker.counters.restarts, tracker.counters.epochs) == (1, 0, 0, 6)


def test_two_outliers_in_a_row_far_apart_are_both_dropped():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker.step(epoch(0, z))
    assert tracker.step(epoch(10**18, z)) is None
    assert tracker.step(epoch(2 * 10**18, z)) is None       # not within the bound of the first
    assert tracker.step(epoch(100_000_000, z)) is not None
    assert tracker.counters.future_timestamp == 2 and tracker.last_t_ns == 100_000_000


def test_a_real_jump_after_a_long_outage_is_confirmed_by_the_next_epoch_and_restarts():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    tracker.step(epoch(0, readings(np.array([1.0, 1.0]), offsets)))
    back = MAX_FORWARD_STEP_NS + 3_600_000_000_000           # an hour later
    z = readings(np.array([6.0, 5.0]), offsets)
    assert tracker.step(epoch(back, z)) is None              # held as a candidate time base
    est = tracker.step(epoch(back + 100_000_000, z))
    assert est is not None and est.t_ns == back + 100_000_000
    assert np.linalg.norm(est.position - [6.0, 5.0]) < 2.0
    assert (tracker.counters.future_timestamp, tracker.counters.restarts) == (1, 1)
    assert tracker.step(epoch(back + 200_000_000, z)) is not None


def test_a_jump_within_the_bound_is_fused_at_once():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker.step(epoch(0, z))
    assert tracker.step(epoch(MAX_FORWARD_STEP_NS, z)) is not None
    assert (tracker.counters.future_timestamp, tracker.counters.restarts) == (0, 1)


def test_a_diverging_update_is_not_reported_and_the_track_restarts():
    offsets = np.zeros((1, 2))
    z = readings(np.array([4.0, 3.0]), offsets)
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    assert tracker.step(epoch(0, z)).start == "first"
    # Unvalidated on purpose: a PathLossModelMsg can no longer carry such a sigma.
    tracker.set_path_loss(pathloss.LogDistance(A=-40.0, n=2.0, sigma=1e-200))
    assert tracker.step(epoch(100_000_000, z + 3.0)) is None
    assert tracker.counters.diverged == 1 and not tracker.started
    tracker.set_path_loss(MODEL)
    est = tracker.step(epoch(200_000_000, z))
    assert est is not None and est.start == "diverged"
    assert np.linalg.norm(est.position - [4.0, 3.0]) < 0.5
    assert np.isfinite(est.covariance).all() and tracker.counters.starts == 2


def test_a_new_model_applies_from_the_next_update_and_keeps_the_track():
    offsets = np.zeros((1, 2))
    tracker = FormationTracker(settings(), RN, offsets, MODEL)
    tracker.step(epoch(0, readings(np.array([4.0, 3.0]), offsets)))
    before = tracker.engine.x.copy()
    brighter = pathloss.LogDistance(A=-30.0, n=2.0, sigma=2.0)
    tracker.set_path_loss(brighter, np.full((1, 4), -10.0))  # the same mean RSS as before
    np.testing.assert_array_equal(tracker.engine.x, before)
    est = tracker.step(epoch(0, readings(np.array([4.0, 3.0]), offsets)))
    assert tracker.measurement.path_loss is brighter
    assert np.linalg.norm(est.position - [4.0, 3.0]) < 0.5


def test_model_for_formation_maps_offsets_by_name():
    msg = PathLossModelMsg(t_ns=0, kind="log", A=-41.0, n=2.1, sigma=3.0, n_samples=1,
                           residual_sigma=3.0, fitted_at_ns=0,
                           rx_offsets={"r1": 1.5, "zz": 9.0}, tx_offsets={"b": -2.0})
    model, bias = model_for_formation(msg, RN_NAMES, ["a", "b"])
    assert model == pathloss.LogDistance(A=-41.0, n=2.1, sigma=3.0)
    np.testing.assert_array_equal(bias, [[0, 1.5, 0, 0], [-2.0, -0.5, -2.0, -2.0]])
    ieee = PathLossModelMsg(t_ns=0, kind="ieee", A=0.0, n=2.0, sigma=2.5, pt_dbm=3.0,
                            n_samples=1, residual_sigma=2.5, fitted_at_ns=0)
    assert model_for_formation(ieee, RN_NAMES, ["a"])[0] == pathloss.IEEE802154(3.0, 2.5)


# ---------------------------------------------------------------------------------- geometry


def test_the_slant_range_model_matches_its_finite_difference_jacobian():
    heights = np.array([[0.8, 1.1, 0.9, 1.3], [0.5, 0.2, 0.4, 0.6]])
    model = SlantRangeMeasurementModel(RN, MODEL, None, heights)
    x = np.array([[2.5, 1.5, 0.3, -0.2]])
    offsets = np.array([[[0.0, 0.0], [0.4, -0.3]]])
    H = model.jacobian(x[0], offsets[0])
    numeric = np.zeros_like(H)
    for k in range(4):
        step = np.zeros(4)
        step[k] = 1e-6
        numeric[:, k] = (model.h(x[0] + step, offsets[0]) - model.h(x[0] - step, offsets[0])) / 2e-6
    np.testing.assert_allclose(H, numeric, atol=1e-6)
    d = np.sqrt(np.sum((x[0, :2] + offsets[0][:, None] - RN) ** 2, axis=-1) + heights ** 2)
    np.testing.assert_allclose(model.h(x[0], offsets[0]), MODEL.mean_rss(d).ravel())
    flat = SlantRangeMeasurementModel(RN, MODEL, None, np.zeros((2, 4)))
    plain = RssMeasurementModel(RN, MODEL)
    np.testing.assert_allclose(flat.h(x[0], offsets[0]), plain.h(x[0], offsets[0]))


def test_the_floor_outline_contains_and_projects():
    outline = FloorOutline([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4], [0, 0]])  # an L
    assert outline.contains(np.array([1.0, 3.0])) and not outline.contains(np.array([3.0, 3.0]))
    point, outward = outline.project(np.array([3.0, 2.5]))
    np.testing.assert_allclose(point, [3.0, 2.0])
    np.testing.assert_allclose(outward, [0.0, 1.0])
    point, outward = outline.project(np.array([1.0, 1.0]))
    assert outward is None and point.tolist() == [1.0, 1.0]
    lo, hi = outline.bounds()
    assert lo.tolist() == [0, 0] and hi.tolist() == [4, 4]


def test_the_tracker_keeps_its_host_on_the_floor():
    offsets = np.zeros((1, 2))
    outline = FloorOutline([[0, 0], [5, 0], [5, 4], [0, 4]])
    tracker = FormationTracker(settings(), RN, offsets, MODEL, outline=outline)
    beyond = readings(np.array([7.0, 5.5]), offsets)         # readings of a place off the floor
    for k in range(10):
        est = tracker.step(epoch(k * 100_000_000, beyond))
        assert est.position[0] <= 5.0 and est.position[1] <= 4.0
    assert tracker.counters.projected > 0
    np.testing.assert_allclose(est.position, [5.0, 4.0], atol=0.3)


# ---------------------------------------------------------------------------------- links


def two_trackers(truth_a, truth_b, P_scale=1.0):
    trackers = []
    for truth in (truth_a, truth_b):
        t = FormationTracker(settings(), RN, np.zeros((1, 2)), MODEL)
        t.step(epoch(0, readings(np.asarray(truth, float), np.zeros((1, 2)))))
        t.engine.P[0] *= P_scale
        trackers.append(t)
    return trackers


def test_a_link_reading_pulls_both_tracks_towards_the_measured_distance():
    a, b = two_trackers([2.0, 3.0], [6.0, 3.0])
    a.engine.x[0, :2], b.engine.x[0, :2] = [1.0, 3.0], [7.0, 3.0]     # 6 m apart, truly 4 m
    link = pathloss.LogDistance(A=-45.0, n=2.0, sigma=1.0)
    P_before = a.engine.P[0].copy(), b.engine.P[0].copy()
    rss = float(link.mean_rss(np.array(4.0)))
    report = joint_link_update(a, 0, b, 0, 1, rss, link)
    assert report.used and report.nis > 0
    gap = np.linalg.norm(a.engine.x[0, :2] - b.engine.x[0, :2])
    assert 4.0 < gap < 6.0
    assert a.engine.x[0, 0] > 1.0 and b.engine.x[0, 0] < 7.0       # both moved inwards
    assert np.trace(a.engine.P[0][:2, :2]) < np.trace(P_before[0][:2, :2]) + 1e-9
    assert a.counters.link_updates == b.counters.link_updates == 1


def test_a_link_in_the_past_or_before_a_track_starts_is_dropped():
    a, b = two_trackers([2.0, 3.0], [6.0, 3.0])
    link = pathloss.LogDistance(A=-45.0, n=2.0, sigma=1.0)
    a.step(epoch(1_000, readings(np.array([2.0, 3.0]), np.zeros((1, 2)))))
    x = a.engine.x.copy()
    assert not joint_link_update(a, 0, b, 0, 500, -60.0, link).used
    np.testing.assert_array_equal(a.engine.x, x)
    idle = FormationTracker(settings(), RN, np.zeros((1, 2)), MODEL)
    assert not joint_link_update(a, 0, idle, 0, 2_000, -60.0, link).used
    assert a.counters.links_dropped == 2


def test_the_gate_rejects_an_impossible_link_reading():
    a, b = two_trackers([2.0, 3.0], [6.0, 3.0], P_scale=0.01)
    link = pathloss.LogDistance(A=-45.0, n=2.0, sigma=1.0)
    x = a.engine.x.copy()
    report = joint_link_update(a, 0, b, 0, 1, -110.0, link, RobustUpdate("gate"))
    assert not report.used and report.nis > 100
    np.testing.assert_array_equal(a.engine.x, x)


def test_step_many_is_step_bit_for_bit_whatever_else_is_stacked():
    """Twenty formations of two nodes, each with its own offsets, model offsets, attitude and
    times, advanced together in one stacked update per wave and one at a time: the same bits."""
    rng = np.random.default_rng(11)
    body = np.array([[0.0, 0.0], [0.0, -0.5]])

    def trackers():
        out = []
        for k in range(20):
            bias = rng.normal(0, 1.0, (2, 4))
            out.append(FormationTracker(settings(), RN, body, MODEL, bias, formation=f"f{k}"))
        return out

    rng_state = rng.bit_generator.state
    alone, together = trackers(), None
    rng.bit_generator.state = rng_state
    together = trackers()
    plans = []
    for step in range(15):
        wave = []
        for k in range(20):
            if rng.random() < 0.2:
                continue  # formations report at their own times
            host = np.array([1.0 + 0.3 * step, 1.5 + 0.1 * k])
            yaw = rng.normal(0, 0.5)
            c, s = np.cos(yaw), np.sin(yaw)
            offsets = body @ np.array([[c, s], [-s, c]])
            z = readings(host, offsets, rng, 2.0) + alone[k].measurement.bias
            z[rng.random(z.shape) < 0.2] = np.nan
            t = 10**9 + step * 100_000_000 + int(rng.integers(0, 5_000_000))
            wave.append((k, epoch(t, z, attitude=np.array([[0, 0, yaw]] * 2))))
        plans.append(wave)
    for wave in plans:
        one = [alone[k].step(e) for k, e in wave]
        many = step_many([(together[k], e) for k, e in wave])
        assert len(one) == len(many)
        for a, b in zip(one, many):
            assert (a is None) == (b is None)
            if a is not None:
                assert a.position.tobytes() == b.position.tobytes()
                assert a.covariance.tobytes() == b.covariance.tobytes()
                assert a.start == b.start and a.nis == b.nis or (np.isnan(a.nis) and np.isnan(b.nis))
