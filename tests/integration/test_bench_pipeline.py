"""A very short run of `cofuse bench pipeline` through both of its routing paths (two routers,
two fusers): the rows it writes have the documented keys and consistent numbers. Not a
measurement: nothing here bounds a latency or a rate beyond "something came through"."""

from __future__ import annotations

import json
import subprocess

import pytest

from .conftest import COFUSE, REPO

pytestmark = pytest.mark.integration

KEYS = {"formations", "rate_hz", "imu_rate_hz", "fusers", "routers", "offered_per_s",
        "delivered_per_s", "lost_fraction", "latency_p50_ms", "latency_p99_ms",
        "attitude_wait_p99_ms", "processing_p99_ms", "cpu_fraction", "fuser_us_per_update",
        "memory_after_warmup_mb", "memory_peak_mb", "fuser_memory_growth", "load_kept_up",
        "fuser_inbox_full"}


def test_a_tiny_pipeline_run_writes_consistent_rows(tmp_path):
    out = tmp_path / "rows.json"
    result = subprocess.run(
        [*COFUSE, "bench", "pipeline", "--formations", "2,3",
         "--rate", "10", "--imu-rate", "10", "--warmup", "1", "--duration", "2", "--fusers", "2",
         "--routers", "2", "--json", str(out), "--run-dir", str(tmp_path / "runs")],
        cwd=REPO, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "knee:" in result.stdout
    rows = json.loads(out.read_text())
    assert [row["formations"] for row in rows] == [2, 3]
    for row in rows:
        assert KEYS <= set(row)
        assert (row["fusers"], row["routers"], row["rate_hz"], row["imu_rate_hz"]) == (2, 2, 10, 10)
        # Every round of the 2 s window is offered once: K formations at 10 Hz.
        assert row["offered_per_s"] == pytest.approx(10 * row["formations"])
        # Readings ingested on the first router reached the fusers and the consumer on the second.
        assert 0 < row["delivered_per_s"] <= row["offered_per_s"]
        assert row["lost_fraction"] == pytest.approx(1 - row["delivered_per_s"] / row["offered_per_s"])
        assert 0 <= row["attitude_wait_p99_ms"] <= 100.0  # at most one IMU period at 10 Hz
        assert row["latency_p50_ms"] <= row["latency_p99_ms"]
        assert set(row["cpu_fraction"]) == {"router/a", "router/b", "fuse/f0", "fuse/f1",
                                            "bench-consumer/main", "bench-load/main"}
        assert all(share >= 0 for share in row["cpu_fraction"].values())
        assert row["fuser_us_per_update"] > 0
        # 1 s warm-up + 2 s window + 1 s tail at 10 Hz: 40 rounds of one batch per MN.
        assert row["rss_published"] == 40 * 2 * row["formations"]
        assert 0 < row["rss_received"] <= row["rss_published"]
        for name, peak in row["memory_peak_mb"].items():
            assert peak >= row["memory_after_warmup_mb"][name] > 0
