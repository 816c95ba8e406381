"""The pipeline benchmark's maths: its schedule, the latency split into attitude wait and
processing, delivery and loss (and where it was), the fusers' Health over a run, the row's derived
figures and the knee. No processes, no clocks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cofuse.services.bench import stats
from cofuse.services.bench.consumer import HealthNote
from cofuse.services.bench.pipeline import describe_loss, describe_warnings, format_row
from cofuse.services.bench.schedule import Schedule
from cofuse.services.cli import main as cofuse

START = 1_700_000_000_000_000_000
MS = 1_000_000
SECOND = 1_000_000_000
FULL = 20  # readings of a round: 2 MNs × 10 RNs


def brute_force_wait(schedule: Schedule, k: int, t: int) -> int:
    """The first attitude sample of each node at or after t, by walking the samples."""
    waits = []
    for phase in schedule.attitude_phase_ns[k]:
        sample = START + int(phase)
        while sample < t:
            sample += schedule.imu_period_ns
        waits.append(sample - t)
    return max(waits)


def test_rounds_are_spread_over_the_period_and_attitude_phases_within_the_imu_period():
    schedule = Schedule(START, 4, rate_hz=10, imu_rate_hz=20)
    assert schedule.rss_phase_ns.tolist() == [0, 25 * MS, 50 * MS, 75 * MS]
    phases = schedule.attitude_phase_ns
    assert phases.shape == (4, 2)
    assert phases.min() >= 0 and phases.max() < schedule.imu_period_ns
    assert len(set(phases.ravel().tolist())) == 8  # no two IMUs in step
    # The largest gap between consecutive phases is well under the period (no clusters).
    ordered = np.sort(phases.ravel())
    gaps = np.diff(np.append(ordered, ordered[0] + schedule.imu_period_ns))
    assert gaps.max() < 3 * schedule.imu_period_ns / 8


def test_round_index_inverts_round_time_and_rejects_other_times():
    schedule = Schedule(START, 3, rate_hz=10, imu_rate_hz=10)
    k = np.array([0, 1, 2, 1])
    r = np.array([0, 5, 17, 2])
    t = schedule.round_time_ns(k, r)
    assert schedule.round_index(k, t).tolist() == r.tolist()
    assert schedule.round_index(k, t + 1).tolist() == [-1] * 4
    assert schedule.round_index([0], [START - schedule.period_ns]).tolist() == [-1]


def test_rounds_between_counts_each_round_in_the_half_open_window():
    schedule = Schedule(START, 4, rate_hz=10, imu_rate_hz=10)
    second = 1_000_000_000
    assert schedule.rounds_between(START, START + second) == 40
    assert schedule.rounds_between(START + 2 * second, START + 3 * second) == 40
    # [start, start + 25 ms) holds only formation 0's round 0; its end is excluded.
    assert schedule.rounds_between(START, START + 25 * MS) == 1
    assert schedule.rounds_between(START - second, START) == 0


def test_rounds_in_lists_exactly_the_rounds_rounds_between_counts():
    schedule = Schedule(START, 4, rate_hz=10, imu_rate_hz=10)
    begin, end = START + 130 * MS, START + 1_030 * MS
    k, r = schedule.rounds_in(begin, end)
    t = schedule.round_time_ns(k, r)
    assert len(k) == schedule.rounds_between(begin, end) == 36
    assert ((t >= begin) & (t < end)).all()
    # Formation 0's rounds at 0.2..1.0 s, formation 3's (75 ms later) at 0.175..0.975 s.
    assert r[k == 0].tolist() == list(range(2, 11)) and r[k == 3].tolist() == list(range(1, 10))
    assert len(set(zip(k.tolist(), r.tolist()))) == 36
    assert [len(a) for a in schedule.rounds_in(START, START)] == [0, 0]


@pytest.mark.parametrize("imu_rate", [10.0, 20.0, 7.0])
def test_attitude_wait_is_the_last_nodes_first_sample_at_or_after_the_round(imu_rate):
    schedule = Schedule(START, 5, rate_hz=10, imu_rate_hz=imu_rate)
    k = np.repeat(np.arange(5), 12)
    r = np.tile(np.arange(12), 5)
    t = schedule.round_time_ns(k, r)
    waits = schedule.attitude_wait_ns(k, t)
    assert waits.tolist() == [brute_force_wait(schedule, int(a), int(b)) for a, b in zip(k, t)]
    assert waits.min() >= 0 and waits.max() < schedule.imu_period_ns


def test_a_sample_exactly_at_the_round_time_means_no_wait():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10, nodes_per_formation=1)
    assert schedule.attitude_phase_ns.tolist() == [[0]]
    assert schedule.attitude_wait_ns([0], [START + 3 * schedule.period_ns]).tolist() == [0]


def window(schedule: Schedule, begin_s: float, end_s: float) -> tuple[int, int]:
    return START + round(begin_s * 1e9), START + round(end_s * 1e9)


def test_latency_splits_into_attitude_wait_and_processing_with_loss_and_duplicates():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=20)
    span = window(schedule, 1.0, 2.0)  # rounds 10..19 of both formations: 20 offered
    k = np.array([0, 1, 0, 1, 0, 0, 1, 1])
    r = np.array([10, 10, 11, 19, 11, 9, 20, 12])
    t = schedule.round_time_ns(k, r)
    processing = np.array([5, 7, 9, 11, 2, 1, 1, 13]) * MS
    received = t + schedule.attitude_wait_ns(k, t) + processing
    received[4] = received[2] + 50 * MS  # a second arrival of (0, 11): a duplicate, not counted
    names = ["cart1", "cart2", "cart1", "cart2", "cart1", "cart1", "cart2", "ghost"]
    arrival = stats.Arrival(
        formation=stats.formation_indices(names, {"cart1": 0, "cart2": 1}), t_ns=t,
        received_ns=received, readings=np.full(len(t), FULL))
    split = stats.latencies(schedule, span, arrival, FULL)
    # Round 9 is before the window and round 20 after it; "ghost" is no formation of the site.
    assert (split.offered, split.delivered, split.incomplete, split.duplicates) == (20, 4, 0, 1)
    assert sorted(split.processing_ms.tolist()) == pytest.approx([5, 7, 9, 11])
    assert split.latency_ms == pytest.approx(split.attitude_wait_ms + split.processing_ms)
    expected_wait = [brute_force_wait(schedule, int(a), int(b)) / MS
                     for a, b in zip(k[[0, 1, 2, 3]], t[[0, 1, 2, 3]])]
    assert sorted(split.attitude_wait_ms.tolist()) == pytest.approx(sorted(expected_wait))


def test_an_estimate_off_the_schedule_is_not_a_delivery():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    t = schedule.round_time_ns([0], [10]) + 1
    split = stats.latencies(schedule, window(schedule, 1.0, 2.0),
                            stats.Arrival(np.array([0]), t, t + 10 * MS, np.array([FULL])), FULL)
    assert (split.offered, split.delivered) == (10, 0)


def test_an_estimate_missing_a_nodes_readings_does_not_deliver_its_round():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 2.0)  # rounds 10..19 of both formations: 20 offered
    k = np.array([0, 1, 1, 0])
    r = np.array([10, 10, 10, 11])
    t = schedule.round_time_ns(k, r)
    received = t + schedule.attitude_wait_ns(k, t) + np.array([3, 5, 40, 7]) * MS
    # (0, 10): one node's batch lost, the round fused with half its readings: not delivered.
    # (1, 10): first half a round (from one fuser), then whole (another): delivered by the
    # whole one, 40 ms. (0, 11): a track's first estimate, pooled from two rounds.
    readings = np.array([FULL // 2, FULL // 2, FULL, 2 * FULL])
    split = stats.latencies(schedule, span, stats.Arrival(k, t, received, readings), FULL)
    assert (split.offered, split.delivered, split.incomplete, split.duplicates) == (20, 2, 1, 1)
    assert split.first_lost_ns == t[0]  # (0, 10): the window's first round
    assert sorted(split.processing_ms.tolist()) == pytest.approx([7, 40])


def usage(**cpu: float) -> stats.Usage:
    return stats.Usage(wall_s=2.0, cpu_s=cpu,
                       memory_after_warmup_mb={name: 100.0 for name in cpu},
                       memory_peak_mb={name: 100.0 + 10.0 * i for i, name in enumerate(cpu)})


def health(process: str, t_s: float, *, depth: float = 0, age: float = 0.0,
           wait: float | None = None, p99: int = 0, batches: int = 0, attitude: int = 0,
           inbox_full: int = 0, **counters: int) -> HealthNote:
    """A fuser's Health `t_s` after START, as the fuser publishes it: the inbox's levels in
    gauges (shared/inbox.py), its latency in counters (services/fuse/cli.py)."""
    return HealthNote(process, START + round(t_s * SECOND),
                      {"batches": batches, "attitude_samples": attitude, "inbox_full": inbox_full,
                       "latency_p99_ms": p99, **counters},
                      {"inbox_depth": depth, "inbox_oldest_age_s": age,
                       "inbox_max_wait_s": age if wait is None else wait})


def overloaded(process: str = "fuse/f0", first_drop_at: int = 9) -> list[HealthNote]:
    """One Health a second; the queue grows from 2 s on and the inbox is full by
    `first_drop_at` s (its first Health counting a drop)."""
    notes = []
    for second in range(12):
        growing = max(0, second - 1)
        notes.append(health(process, second, depth=1000 * growing, age=0.25 * growing,
                            p99=100 + 250 * growing, batches=100 * second,
                            attitude=100 * second,
                            inbox_full=0 if second < first_drop_at else 500 * second))
    return notes


def test_a_fusers_health_shows_its_queue_age_growing_before_its_first_drop():
    notes = overloaded()
    notes.insert(0, health("fuse/f0", 0.5, age=3.0, wait=4.0, p99=9000))  # a warm-up stall
    # After the window: the last rounds released by the wall-clock rule, and a stop.
    notes.append(health("fuse/f0", 12.5, p99=20_000, batches=1200, attitude=1200,
                        inbox_full=5500))
    random = np.random.default_rng(1).permutation(len(notes))  # arrival order is not time order
    summary = stats.fuser_health([notes[i] for i in random],
                                 window_ns=(START + SECOND, START + 11 * SECOND))
    f0 = summary["fuse/f0"]
    assert f0.healths == 14
    # Peaks of the Health in the window (1..11 s): not the warm-up's stall nor the end's release.
    assert f0.queue_age_peak_s == pytest.approx(0.25 * 10)
    assert f0.depth_peak == 10_000 and f0.latency_p99_peak_ms == 100 + 250 * 10
    # The first Health with a drop is at 9 s, 8 s into the window; the five before it, in order.
    assert f0.first_drop_s == pytest.approx(8.0)
    assert [h.t_s for h in f0.before_drop] == pytest.approx([3, 4, 5, 6, 7])
    assert [h.oldest_age_s for h in f0.before_drop] == pytest.approx([0.75, 1.0, 1.25, 1.5, 1.75])
    assert [h.latency_p99_ms for h in f0.before_drop] == [850, 1100, 1350, 1600, 1850]
    assert all(h.dropped == 0 for h in f0.before_drop)
    # The counts are the last Health's.
    assert (f0.batches, f0.attitude_samples, f0.dropped, f0.queued_at_end) == (1200, 1200, 5500, 0)


def test_a_fuser_that_never_dropped_or_dropped_before_its_first_health():
    quiet = [health("fuse/f0", s, age=0.001 * s, p99=90) for s in range(5)]
    early = [health("fuse/f1", s, inbox_full=3) for s in range(3)]
    summary = stats.fuser_health(quiet + early, (START, START + 10 * SECOND))
    assert summary["fuse/f0"].first_drop_s is None and summary["fuse/f0"].before_drop == []
    assert summary["fuse/f0"].queue_age_peak_s == pytest.approx(0.004)
    assert summary["fuse/f1"].first_drop_s == 0.0 and summary["fuse/f1"].before_drop == []


def test_a_level_is_read_from_gauges_before_counters_and_is_nan_when_absent():
    note = HealthNote("fuse/f0", START, {"latency_p99_ms": 70}, {"inbox_depth": 4.0})
    assert stats.level(note, "inbox_depth") == 4.0
    assert stats.level(note, "latency_p99_ms") == 70.0
    assert math.isnan(stats.level(note, "inbox_oldest_age_s"))
    moved = HealthNote("fuse/f0", START, {"latency_p99_ms": 70}, {"latency_p99_ms": 12.5})
    assert stats.level(moved, "latency_p99_ms") == 12.5


def delivered(schedule: Schedule, rounds: range) -> stats.Arrival:
    k = np.repeat(np.arange(schedule.formations), len(rounds))
    r = np.tile(np.asarray(rounds), schedule.formations)
    t = schedule.round_time_ns(k, r)
    return stats.Arrival(k, t, t + schedule.attitude_wait_ns(k, t) + 4 * MS,
                         np.full(len(t), FULL))


def summarize(schedule: Schedule, span: tuple[int, int], arrival: stats.Arrival,
              notes: list[HealthNote], cpu: dict[str, float], **figures) -> stats.PipelineRow:
    fusers = [name for name in cpu if name.startswith("fuse/")]
    defaults = dict(routers=1, warmup_s=1.0, consumer_dropped=0, rss_published=0,
                    attitude_published=0, load_lag_p99_ms=0.5, load_lag_max_ms=1.0,
                    load_kept_up=True)
    final = figures.pop("final", {})
    return stats.summarize(schedule, span, arrival, usage(**cpu), notes, final, fusers=fusers,
                           readings_per_round=FULL, **(defaults | figures))


def test_summarize_derives_rates_loss_cpu_shares_and_fuser_cost():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 3.0)  # 40 rounds offered
    notes = [health(f"fuse/f{i}", 3.5, batches=30, attitude=30) for i in range(2)]
    row = summarize(schedule, span, delivered(schedule, range(10, 25)), notes,
                    {"fuse/f0": 0.3, "fuse/f1": 0.5, "router/a": 0.2}, routers=2,
                    rss_published=60, attitude_published=60)
    assert row.offered_per_s == 20.0 and row.delivered_per_s == 15.0
    assert row.lost_fraction == pytest.approx(1 - row.delivered_per_s / row.offered_per_s)
    assert row.processing_p99_ms == pytest.approx(4.0)
    assert row.latency_p99_ms <= row.attitude_wait_p99_ms + row.processing_p99_ms + 1e-9
    assert row.cpu_fraction == pytest.approx({"fuse/f0": 0.15, "fuse/f1": 0.25, "router/a": 0.1})
    assert row.fuser_us_per_update == pytest.approx(0.8 / 30 * 1e6)
    assert row.fuser_memory_growth == pytest.approx(0.1)  # fuse/f1: 100 MB → 110 MB
    assert (row.fusers, row.routers, row.duration_s) == (2, 2, 2.0)
    assert (row.rss_received, row.attitude_received, row.lost_on_the_way) == (60, 60, 0)
    assert row.first_drop_s is None and row.queue_age_before_drop_s is None


def test_summarize_tells_loss_on_the_way_from_loss_in_the_inbox_and_finds_the_first_drop():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 11.0)
    # f1 drops first (its first Health with a drop at 6 s), f0 later (at 9 s); a Health of a
    # process that is no fuser of the run is ignored.
    notes = (overloaded("fuse/f0", first_drop_at=9) + overloaded("fuse/f1", first_drop_at=6)
             + [health("fuse/old", 5, inbox_full=99, batches=10**6)])
    row = summarize(schedule, span, delivered(schedule, range(10, 60)), notes,
                    {"fuse/f0": 1.0, "fuse/f1": 1.0}, rss_published=6000, attitude_published=6000)
    assert row.lost_fraction == pytest.approx(0.5)  # 50 of the 100 rounds of each formation
    # Each fuser's last Health: 1100 + 1100 taken, 5500 dropped, 10 000 still queued.
    assert (row.rss_received, row.attitude_received) == (2200, 2200)
    assert (row.fuser_inbox_full, row.fuser_queued_at_end) == (11_000, 20_000)
    assert row.lost_on_the_way == 12_000 - 4400 - 11_000 - 20_000
    assert row.first_drop_s == pytest.approx(5.0)
    # f1's last Health before its drop (5 s): 4 s of growth.
    assert row.queue_age_before_drop_s == pytest.approx(1.0)
    assert row.latency_p99_before_drop_ms == 1100
    assert row.queue_age_peak_s == pytest.approx(2.5)
    assert set(row.fuser_health) == {"fuse/f0", "fuse/f1"}


def test_the_health_a_fuser_publishes_as_it_stops_counts_what_it_received_by_then():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 2.0)
    # The consumer's last Health of f0 (at 2.5 s) still had 40 messages to come through Zenoh
    # and 6 queued; the one at its stop (3.5 s) has them all taken, and 4 more estimates
    # (published after the consumer stopped: they cannot count against it).
    seen = [health("fuse/f0", 2.5, depth=6, batches=12, attitude=12, estimates=10)]
    final = {"fuse/f0": health("fuse/f0", 3.5, batches=30, attitude=30, estimates=14)}
    arrival = delivered(schedule, range(10, 20))
    row = summarize(schedule, span, arrival, seen, {"fuse/f0": 1.0}, rss_published=30,
                    attitude_published=30, final=final)
    assert (row.rss_received, row.attitude_received, row.fuser_queued_at_end) == (30, 30, 0)
    assert row.lost_on_the_way == 0
    assert (row.estimates_published, row.estimates_lost_on_the_way) == (10, 0)
    assert row.fuser_health["fuse/f0"].healths == 1  # the series is the consumer's
    without = summarize(schedule, span, arrival, seen, {"fuse/f0": 1.0}, rss_published=30,
                        attitude_published=30)
    assert (without.rss_received, without.fuser_queued_at_end, without.lost_on_the_way) == (
        12, 6, 60 - 24 - 6)
    # A fuser the consumer never heard from is summarised from its last Health alone.
    alone = stats.fuser_health([], (START, START + SECOND), final=final)
    assert alone["fuse/f0"].batches == 30 and alone["fuse/f0"].healths == 1


def test_the_summary_says_in_words_where_rounds_were_lost_and_what_health_showed_before():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 11.0)  # rounds 10..109 of each formation: 200 offered
    notes = overloaded("fuse/f0", first_drop_at=9)
    arrival = delivered(schedule, range(10, 100))
    # Three rounds of cart2 (50..52, read from 5.05 s) came with one node's batch missing.
    arrival.readings[90 + 40:90 + 43] = FULL // 2
    row = summarize(schedule, span, arrival, notes, {"fuse/f0": 1.0},
                    rss_published=30_000, attitude_published=10_000)
    loss = describe_loss(row)
    assert loss[0] == ("Lost 23 of the window's 200 rounds (3 of them came with a node's "
                       "readings missing).")
    # 40 000 published, 2200 taken, 5500 dropped, 10 000 queued: 22 300 never reached the fuser.
    assert loss[1] == ("Over the whole run the loss was mostly on the way to the fusers. Of the "
                       "40000 messages published "
                       "(RSS and attitude), 22300 (55.8%) never reached a fuser (Zenoh drops a "
                       "put it cannot queue, and nothing counts it); the fusers' inboxes dropped "
                       "5500 and still held 10000 at the end; of the 0 estimates they published, "
                       "at least 0 never reached the consumer.")
    warnings = describe_warnings(row)
    assert warnings == [
        # Its Health at 4..8 s: 3..7 s of growth.
        "fuse/f0 first dropped by 8.0 s into the window; its Health before it showed inbox "
        "depth 3000, 4000, 5000, 6000, 7000; oldest queued 0.75, 1.00, 1.25, 1.50, 1.75 s; "
        "latency p99 850, 1100, 1350, 1600, 1850 ms",
        "The first lost round was read 4.0 s into the window.",
        # Its Health at 1..5 s, before 5.05 s.
        "fuse/f0's Health before it showed inbox depth 0, 1000, 2000, 3000, 4000; oldest queued "
        "0.00, 0.25, 0.50, 0.75, 1.00 s; latency p99 100, 350, 600, 850, 1100 ms"]
    assert row.first_loss_s == pytest.approx(4.05)
    assert (row.queue_age_before_loss_s, row.latency_p99_before_loss_ms) == (1.0, 1100)
    assert format_row(row).splitlines()[1:] == [f"       {line}" for line in loss + warnings]


def test_where_says_the_inbox_or_no_message_when_nothing_was_lost_on_the_way():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 2.0)
    notes = [health("fuse/f0", 2.5, batches=25, attitude=25, inbox_full=10)]
    row = summarize(schedule, span, delivered(schedule, range(10, 18)), notes, {"fuse/f0": 1.0},
                    rss_published=30, attitude_published=30)
    assert describe_loss(row)[1].startswith(
        "Over the whole run the loss was mostly in the fusers' inboxes (full). Of the 60 messages "
        "published (RSS and attitude), 0 (0.0%)")
    # The fuser published 30 estimates, the consumer noted 8 and its inbox dropped 4: 18 were
    # lost on their way to it.
    arrival = delivered(schedule, range(10, 18))
    notes = [health("fuse/f0", 2.5, batches=30, attitude=30, estimates=30)]
    row = summarize(schedule, span, arrival, notes, {"fuse/f0": 1.0}, rss_published=30,
                    attitude_published=30, consumer_dropped=4)
    assert (row.estimates_published, row.estimates_received) == (30, 8)
    assert row.estimates_lost_on_the_way == 18
    assert describe_loss(row)[1] == (
        "Over the whole run the loss was mostly on the way from the fusers to the consumer. Of "
        "the 60 messages published (RSS and attitude), 0 (0.0%) never reached a fuser (Zenoh "
        "drops a put it cannot queue, and nothing counts it); the fusers' inboxes dropped 0 and "
        "still held 0 at the end; of the 30 estimates they published, at least 18 never reached the consumer, whose inbox "
        "dropped 4.")
    # A fuser that goes on publishing after its last Health the consumer saw: no negative loss.
    notes = [health("fuse/f0", 2.5, batches=30, attitude=30, estimates=8)]
    row = summarize(schedule, span, arrival, notes, {"fuse/f0": 1.0}, rss_published=30,
                    attitude_published=30)
    assert row.estimates_lost_on_the_way == 0
    assert describe_loss(row)[1].startswith("Over the whole run no message or estimate was lost "
                                            "or dropped: the rounds were not fused")


def test_nothing_lost_says_nothing_and_nothing_delivered_gives_total_loss():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 0.0, 1.0)
    quiet = [health("fuse/f0", 1.0, batches=10, attitude=10)]
    row = summarize(schedule, span, delivered(schedule, range(10)), quiet, {"fuse/f0": 1.0},
                    rss_published=10, attitude_published=10)
    assert row.lost_fraction == 0.0 and describe_loss(row) == [] and describe_warnings(row) == []
    assert len(format_row(row).splitlines()) == 1
    empty = np.zeros(0, np.int64)
    row = summarize(schedule, span, stats.Arrival(empty, empty, empty, empty), [],
                    {"fuse/f0": 1.0}, consumer_dropped=3, rss_published=20)
    assert row.lost_fraction == 1.0 and row.delivered_per_s == 0.0
    assert math.isnan(row.latency_p99_ms) and math.isnan(row.fuser_us_per_update)
    assert math.isnan(row.queue_age_peak_s) and row.lost_on_the_way == 20
    assert describe_loss(row)[1].endswith("never reached the consumer, whose inbox dropped 3.")


def row(K: int, lost: float, processing_p99: float) -> stats.PipelineRow:
    return stats.PipelineRow(
        formations=K, rate_hz=10, imu_rate_hz=10, fusers=1, routers=1, warmup_s=3,
        duration_s=20, offered_per_s=10 * K, delivered_per_s=10 * K * (1 - lost),
        lost_fraction=lost, duplicates=0, incomplete_rounds=0, consumer_dropped=0,
        fuser_inbox_full=0, rss_published=0, rss_received=0, attitude_published=0,
        attitude_received=0, fuser_queued_at_end=0, lost_on_the_way=0, estimates_published=0,
        estimates_received=0, estimates_lost_on_the_way=0, queue_age_peak_s=0,
        fuser_latency_p99_peak_ms=0, first_drop_s=None, queue_age_before_drop_s=None,
        latency_p99_before_drop_ms=None, first_loss_s=None, queue_age_before_loss_s=None,
        latency_p99_before_loss_ms=None, fuser_health={}, latency_p50_ms=50,
        latency_p99_ms=processing_p99 + 100, latency_max_ms=500, attitude_wait_p50_ms=50,
        attitude_wait_p99_ms=99, processing_p50_ms=1, processing_p99_ms=processing_p99,
        processing_max_ms=processing_p99, cpu_fraction={}, memory_after_warmup_mb={},
        memory_peak_mb={}, fuser_memory_growth=0, fuser_us_per_update=100,
        load_lag_p99_ms=0, load_lag_max_ms=0, load_kept_up=True)


def test_the_knee_is_the_largest_k_with_nothing_lost_and_processing_within_50_ms():
    rows = [row(50, 0.0, 12.0), row(100, 0.0, 49.9), row(200, 0.0, 50.1), row(400, 0.2, 900.0)]
    assert stats.knee(rows) == 100
    # Loss disqualifies even a fast row; the total latency (attitude wait included) does not.
    assert stats.knee([row(50, 0.0, 10.0), row(80, 0.001, 10.0)]) == 50
    assert stats.knee([row(50, 0.0, 60.0)]) is None
    assert stats.knee([row(50, 0.0, 60.0)], max_processing_p99_ms=100.0) == 50
    assert stats.knee([row(50, math.nan, math.nan)]) is None


@pytest.mark.parametrize("args, message", [
    (["--formations", "2", "--fusers", "3"], "--fusers 3 is more than the smallest K"),
    (["--formations", "0"], "Expected `int` >= 1"),
    (["--formations", "5", "--duration", "0.05"], "shorter than one beacon period"),
    (["--formations", "5", "--rate", "-1"], "Expected `float` > 0"),
])
def test_bad_options_are_usage_errors_before_anything_starts(args, message, capsys):
    assert cofuse(["bench", "pipeline", *args]) == 2
    assert message in capsys.readouterr().err


def test_the_load_generator_refuses_what_it_cannot_draw(tmp_path, capsys):
    from cofuse.services.bench.pipeline import write_inputs

    site_file, model_file, _ = write_inputs(2, tmp_path)
    common = ["bench", "load", "--start-ns", "0", "--duration", "1", "--report",
              str(tmp_path / "r.json")]
    site_3d = Path(__file__).resolve().parents[2] / "configs" / "site-3d.toml"
    assert cofuse([*common, "--model", str(model_file), "--site-config", str(site_3d)]) == 2
    assert f"{site_3d}: `dim` is 3" in capsys.readouterr().err
    offsets = tmp_path / "offsets.json"
    offsets.write_text(model_file.read_text().replace('"rx_offsets":{}', '"rx_offsets":{"rn01":2.0}'))
    assert cofuse([*common, "--model", str(offsets), "--site-config", str(site_file)]) == 2
    assert "without per-node offsets" in capsys.readouterr().err
    assert cofuse([*common, "--model", str(model_file), "--site-config", str(site_file),
                   "--rate", "nan"]) == 2
    assert "--rate must be a number > 0" in capsys.readouterr().err
