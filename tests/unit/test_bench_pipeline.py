"""The pipeline benchmark's maths: its schedule, the latency split into attitude wait and
processing, delivery and loss, the row's derived figures and the knee. No processes, no clocks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cofuse.services.bench import stats
from cofuse.services.bench.schedule import Schedule
from cofuse.services.cli import main as cofuse

START = 1_700_000_000_000_000_000
MS = 1_000_000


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
        received_ns=received)
    split = stats.latencies(schedule, span, arrival)
    # Round 9 is before the window and round 20 after it; "ghost" is no formation of the site.
    assert (split.offered, split.delivered, split.duplicates) == (20, 4, 1)
    assert sorted(split.processing_ms.tolist()) == pytest.approx([5, 7, 9, 11])
    assert split.latency_ms == pytest.approx(split.attitude_wait_ms + split.processing_ms)
    expected_wait = [brute_force_wait(schedule, int(a), int(b)) / MS
                     for a, b in zip(k[[0, 1, 2, 3]], t[[0, 1, 2, 3]])]
    assert sorted(split.attitude_wait_ms.tolist()) == pytest.approx(sorted(expected_wait))


def test_an_estimate_off_the_schedule_is_not_a_delivery():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    t = schedule.round_time_ns([0], [10]) + 1
    split = stats.latencies(schedule, window(schedule, 1.0, 2.0),
                            stats.Arrival(np.array([0]), t, t + 10 * MS))
    assert (split.offered, split.delivered) == (10, 0)


def usage(**cpu: float) -> stats.Usage:
    return stats.Usage(wall_s=2.0, cpu_s=cpu,
                       memory_after_warmup_mb={name: 100.0 for name in cpu},
                       memory_peak_mb={name: 100.0 + 10.0 * i for i, name in enumerate(cpu)})


def test_summarize_derives_rates_loss_cpu_shares_and_fuser_cost():
    schedule = Schedule(START, 2, rate_hz=10, imu_rate_hz=10)
    span = window(schedule, 1.0, 3.0)  # 40 rounds offered
    k = np.repeat([0, 1], 15)
    r = np.tile(np.arange(10, 25), 2)
    t = schedule.round_time_ns(k, r)
    received = t + schedule.attitude_wait_ns(k, t) + 4 * MS
    row = stats.summarize(schedule, span, stats.Arrival(k, t, received),
                          usage(**{"fuse/f0": 0.3, "fuse/f1": 0.5, "router/a": 0.2}),
                          fusers=["fuse/f0", "fuse/f1"], routers=2, warmup_s=1.0,
                          consumer_dropped=0, fuser_inbox_full=0, rss_published=60, rss_received=60,
                          load_lag_p99_ms=0.5, load_lag_max_ms=1.0,
                          load_kept_up=True)
    assert row.offered_per_s == 20.0 and row.delivered_per_s == 15.0
    assert row.delivered_per_s <= row.offered_per_s
    assert row.lost_fraction == pytest.approx(1 - row.delivered_per_s / row.offered_per_s)
    assert row.processing_p99_ms == pytest.approx(4.0)
    assert row.latency_p99_ms <= row.attitude_wait_p99_ms + row.processing_p99_ms + 1e-9
    assert row.cpu_fraction == pytest.approx({"fuse/f0": 0.15, "fuse/f1": 0.25, "router/a": 0.1})
    assert row.fuser_us_per_update == pytest.approx(0.8 / 30 * 1e6)
    assert row.fuser_memory_growth == pytest.approx(0.1)  # fuse/f1: 100 MB → 110 MB
    assert (row.fusers, row.routers, row.duration_s) == (2, 2, 2.0)


def test_nothing_delivered_gives_total_loss_and_no_latencies():
    schedule = Schedule(START, 1, rate_hz=10, imu_rate_hz=10)
    empty = np.zeros(0, np.int64)
    row = stats.summarize(schedule, window(schedule, 0.0, 1.0), stats.Arrival(empty, empty, empty),
                          usage(**{"fuse/f0": 1.0}), fusers=["fuse/f0"], routers=1,
                          warmup_s=0.0, consumer_dropped=3, fuser_inbox_full=7,
                          rss_published=20, rss_received=0,
                          load_lag_p99_ms=0.0,
                          load_lag_max_ms=0.0, load_kept_up=True)
    assert row.lost_fraction == 1.0 and row.delivered_per_s == 0.0
    assert math.isnan(row.latency_p99_ms) and math.isnan(row.fuser_us_per_update)


def row(K: int, lost: float, processing_p99: float) -> stats.PipelineRow:
    return stats.PipelineRow(
        formations=K, rate_hz=10, imu_rate_hz=10, fusers=1, routers=1, warmup_s=3,
        duration_s=20, offered_per_s=10 * K, delivered_per_s=10 * K * (1 - lost),
        lost_fraction=lost, duplicates=0, consumer_dropped=0, fuser_inbox_full=0, rss_published=0,
        rss_received=0, latency_p50_ms=50,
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

    site_file, model_file, _, _ = write_inputs(2, tmp_path)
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
