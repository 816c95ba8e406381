"""`cofuse status` without a network: the state of each service from its token and Health, the
table, and the options."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from cofuse.services.status.cli import add_arguments, build_config
from cofuse.services.status.table import ALIVE, GONE, NO_HEALTH, STALE, ServiceTable, render
from cofuse.shared.config import ConfigError
from cofuse.shared.messages import Health

SITE_FILE = Path(__file__).resolve().parents[2] / "configs" / "site.toml"
NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def health(service: str, instance: str, **counters: int) -> Health:
    return Health(t_ns=T0, service=service, instance=instance, started_ns=T0 - 125 * NS,
                  counters=counters)


def state(table: ServiceTable, name: str, now: float) -> str:
    return next(table.state(row, now) for row in table.rows() if row.name == name)


def test_a_service_is_alive_with_a_token_and_fresh_health_and_marked_otherwise():
    table = ServiceTable(stale_s=6.0)
    table.token("fuse", "main", True, now=0.0)
    assert state(table, "fuse/main", 1.0) == NO_HEALTH and not table.reported()
    assert state(table, "fuse/main", 6.5) == STALE  # a token, and never a Health
    table.health("fuse", "main", health("fuse", "main", estimates=3), now=7.0)
    assert state(table, "fuse/main", 7.0) == ALIVE and table.reported()
    assert table.healthy(7.0)
    assert state(table, "fuse/main", 13.5) == STALE and not table.healthy(13.5)
    table.token("fuse", "main", False, now=14.0)
    assert state(table, "fuse/main", 14.0) == GONE
    # Started again: the Health of the process before does not count, the stale time starts
    # afresh.
    table.token("fuse", "main", True, now=20.0)
    assert state(table, "fuse/main", 21.0) == NO_HEALTH and not table.reported()
    assert state(table, "fuse/main", 26.5) == STALE
    table.health("fuse", "main", health("fuse", "main"), now=27.0)
    assert state(table, "fuse/main", 27.0) == ALIVE


def test_a_health_that_arrives_before_the_token_counts():
    table = ServiceTable(stale_s=6.0)
    table.health("ingest", "gw0", health("ingest", "gw0", frames=1), now=5.0)
    table.token("ingest", "gw0", True, now=5.01)
    assert state(table, "ingest/gw0", 5.5) == ALIVE


def test_a_health_without_a_token_is_gone_and_a_vanished_unknown_token_is_ignored():
    table = ServiceTable(stale_s=6.0)
    table.health("calibrate", "main", health("calibrate", "main", fits=1), now=0.0)
    table.token("ingest", "gw0", False, now=0.0)
    assert [row.name for row in table.rows()] == ["calibrate/main"]
    assert state(table, "calibrate/main", 0.0) == GONE
    assert not table.healthy(0.0) and table.reported()
    assert not ServiceTable(6.0).healthy(0.0)  # nothing found is not healthy


def test_the_table_has_a_line_per_service_with_its_non_zero_counters():
    table = ServiceTable(stale_s=6.0)
    table.token("router", "main", True, now=0.0)
    table.token("fuse", "main", True, now=0.0)
    table.health("fuse", "main", health("fuse", "main", estimates=42, malformed=0,
                                        dropped_late=2), now=0.5)
    lines = render(table, site="demo-2d", now=1.0, now_ns=T0)
    assert lines[0] == "site demo-2d: 2 service(s), 1 marked"
    assert lines[1].split() == ["service", "state", "up", "health", "counters"]
    fuse, router = lines[2], lines[3]
    assert fuse.split() == ["fuse/main", "alive", "2m05s", "0.5s", "dropped_late=2",
                            "estimates=42"]
    assert router.startswith("router/main") and "no health" in router
    assert "malformed=0" in render(table, site="demo-2d", now=1.0, now_ns=T0, zeros=True)[2]


def test_on_a_terminal_the_counters_wrap_under_their_column():
    table = ServiceTable(stale_s=6.0)
    table.token("fuse", "main", True, now=0.0)
    counters = {f"counter_{k:02d}": k + 1 for k in range(20)}
    table.health("fuse", "main", health("fuse", "main", **counters), now=0.0)
    lines = render(table, site="s", now=0.0, now_ns=T0, width=80)[2:]
    assert len(lines) > 1 and all(len(line) <= 80 for line in lines)
    column = lines[0].index("counter_00")
    assert all(line[:column].strip() == "" and line[column] != " " for line in lines[1:])
    assert " ".join(" ".join(lines).split()).count("counter_") == 20


def status_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize("argv, message", [
    (("--watch", "0"), "--watch"),
    (("--wait", "nan"), "--wait"),
    (("--stale", "-1"), "--stale"),
    (("--mode", "router"), "--mode router"),
    (("--site-config", "no/such/site.toml"), "no/such/site.toml"),
])
def test_bad_options_are_configuration_errors(argv, message):
    with pytest.raises(ConfigError, match=message):
        build_config(status_args(*argv))


def test_the_site_name_comes_from_the_site_file():
    config = build_config(status_args("--connect", "tcp/127.0.0.1:7000", "--watch", "2",
                                      "--site-config", str(SITE_FILE)))
    assert config.site == "demo-2d" and config.watch_s == 2.0
    assert config.zenoh.connect == ("tcp/127.0.0.1:7000",)
