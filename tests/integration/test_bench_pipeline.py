"""A very short run of `cofuse bench pipeline` through both of its routing paths (two routers,
two fusers): a consumer on the second router receives the estimates of every formation, fused
there from readings published on the first, and the rows it writes have the documented keys and
consistent numbers. Not a measurement: nothing here bounds a latency or a rate beyond "every
formation came through"."""

from __future__ import annotations

import json

import msgspec
import pytest

from cofuse.services.bench.consumer import Arrivals
from cofuse.shared.site import load_site

pytestmark = pytest.mark.integration

KEYS = {"formations", "rate_hz", "imu_rate_hz", "fusers", "routers", "offered_per_s",
        "delivered_per_s", "lost_fraction", "latency_p50_ms", "latency_p99_ms",
        "attitude_wait_p99_ms", "processing_p99_ms", "cpu_fraction", "fuser_us_per_update",
        "memory_after_warmup_mb", "memory_peak_mb", "fuser_memory_growth", "load_kept_up",
        "fuser_inbox_full", "incomplete_rounds", "lost_on_the_way", "queue_age_peak_s",
        "first_drop_s", "queue_age_before_drop_s", "latency_p99_before_drop_ms", "first_loss_s",
        "fuser_health"}
HANG_GUARD_S = 400.0
"""Only ends the wait for a benchmark that hangs: each K takes about 15 s on an idle machine,
and the benchmark's own bounds (two minutes for any process to become ready) come first."""


def option(args: list[str], name: str) -> str:
    return args[args.index(name) + 1]


def test_estimates_fused_on_the_second_router_come_from_readings_on_the_first(launch, tmp_path):
    out, runs = tmp_path / "rows.json", tmp_path / "runs"
    bench = launch("bench", "pipeline", "--formations", "2,3", "--rate", "10", "--imu-rate", "10",
                   "--warmup", "1", "--duration", "2", "--fusers", "2", "--routers", "2",
                   "--json", out, "--run-dir", runs)
    code = bench.wait(HANG_GUARD_S)
    assert code == 0, bench.output()
    assert "knee:" in bench.output()
    rows = json.loads(out.read_text())
    assert [row["formations"] for row in rows] == [2, 3]
    for row in rows:
        run = runs / f"K{row['formations']}"
        # The wiring: the generator on router a; router b connected to a; fusers and
        # consumer on b. Every estimate the consumer noted was fused on b.
        processes = json.loads((run / "processes.json").read_text())
        a, b = (option(processes[f"router/{name}"], "--listen") for name in "ab")
        assert option(processes["router/b"], "--connect") == a
        assert option(processes["bench-load/main"], "--connect") == a
        for name in ("fuse/f0", "fuse/f1", "bench-consumer/main"):
            assert option(processes[name], "--connect") == b
        # Every formation's estimates reached the consumer on b, and every one carries the
        # reading time of a round the generator published on a (or it would not count).
        notes = msgspec.msgpack.decode((run / "arrivals.msgpack").read_bytes(), type=Arrivals)
        formations = {f.name for f in load_site(run / "site.toml").formations}
        assert set(notes.formation) == formations
        assert 0 < row["delivered_per_s"] <= row["offered_per_s"]
        assert row["offered_per_s"] == pytest.approx(10 * row["formations"])
        # The fusers on b received every reading published on a (by the Health each published
        # as it stopped) and together owned every formation.
        assert row["rss_received"] == row["rss_published"] == 40 * 2 * row["formations"]
        assert row["lost_on_the_way"] == 0
        last = {note.process: note.counters for note in notes.fuser_health}
        assert set(last) == {"fuse/f0", "fuse/f1"}
        assert sum(counters["formations_owned"] for counters in last.values()) == row["formations"]

        assert KEYS <= set(row)
        assert (row["fusers"], row["routers"], row["rate_hz"], row["imu_rate_hz"]) == (2, 2, 10, 10)
        assert row["lost_fraction"] == pytest.approx(1 - row["delivered_per_s"] / row["offered_per_s"])
        assert 0 <= row["attitude_wait_p99_ms"] <= 100.0  # at most one IMU period at 10 Hz
        assert row["latency_p50_ms"] <= row["latency_p99_ms"]
        assert set(row["cpu_fraction"]) == set(processes)
        assert all(share >= 0 for share in row["cpu_fraction"].values())
        assert row["fuser_us_per_update"] > 0
        assert set(row["fuser_health"]) == {"fuse/f0", "fuse/f1"}
        assert all(health["healths"] >= 2 for health in row["fuser_health"].values())
        for name, peak in row["memory_peak_mb"].items():
            assert peak >= row["memory_after_warmup_mb"][name] > 0


def test_transport_only_relays_receive_as_fusers_do_and_deliver_every_formation(launch, tmp_path):
    """`--transport-only`: each fuser replaced by a `bench relay` process (services/bench/
    relay.py) that receives as a fuser does and publishes an estimate per complete round: the
    consumer gets every formation's, with whole rounds' readings, and the relays took every
    reading the generator published, between them."""
    out, runs = tmp_path / "rows.json", tmp_path / "runs"
    bench = launch("bench", "pipeline", "--formations", "3", "--rate", "10", "--imu-rate", "10",
                   "--warmup", "1", "--duration", "2", "--fusers", "2", "--transport-only",
                   "--json", out, "--run-dir", runs)
    code = bench.wait(HANG_GUARD_S)
    assert code == 0, bench.output()
    assert "relay(s) that fuse nothing" in bench.output()
    [row] = json.loads(out.read_text())
    assert row["transport_only"] is True and row["fusers"] == 2
    run = runs / "K3"
    processes = json.loads((run / "processes.json").read_text())
    for name in ("fuse/f0", "fuse/f1"):
        assert processes[name][:4] == ["bench", "relay", "--instances", "f0,f1"]
    notes = msgspec.msgpack.decode((run / "arrivals.msgpack").read_bytes(), type=Arrivals)
    assert set(notes.formation) == {f.name for f in load_site(run / "site.toml").formations}
    assert set(notes.readings) == {20}  # 2 MNs x 10 RNs: whole rounds only
    assert row["rss_received"] == row["rss_published"] == 40 * 2 * 3
    assert row["attitude_received"] == row["attitude_published"]
    assert row["lost_on_the_way"] == 0
    assert 0 < row["delivered_per_s"] <= row["offered_per_s"] == pytest.approx(30)
    assert 0 <= row["attitude_wait_p99_ms"] <= 100.0
    assert row["processing_p50_ms"] >= 0  # released only once the attitude is in, as a fuser
