"""Shared service helpers: counters (the Zenoh options: test_zenoh_config.py)."""

from cofuse.shared import service


def test_counters_count_every_drop_and_log_the_first(caplog):
    counters = service.Counters(["frames"])
    for _ in range(3):
        counters.drop("bad_fcs", "frame 1")
    counters.add("frames", 2)
    assert counters.snapshot() == {"frames": 2, "bad_fcs": 3}
    assert sum("bad_fcs" in r.message for r in caplog.records) == 1
