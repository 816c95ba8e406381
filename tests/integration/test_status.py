"""`cofuse status` on a real router with real services: every live service with its Health
counters in one table; a hung service is marked (no health, then stale), a killed one gone."""

from __future__ import annotations

import os
import re
import signal
import subprocess

import pytest
from cofuse.shared import keys
from cofuse.shared.site import load_site

from .conftest import COFUSE, REPO, SITE_FILE, free_port, poll, wait_alive, wait_health

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE).site
ROW = re.compile(r"^(\S+/\S+)\s+(alive|no health|stale|gone)\s+\S+\s+\S+\s+(.*)$")


def rows(text: str) -> dict[str, tuple[str, str]]:
    """service/instance -> (state, counters) of one printed table."""
    return {m[1]: (m[2], m[3]) for m in map(ROW.match, text.splitlines()) if m}


def status(router, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*COFUSE, "status", "--connect", router.endpoint, "--site-config",
                           str(SITE_FILE), *args], capture_output=True, text=True, cwd=REPO,
                          timeout=60)


def last_table(path) -> dict[str, tuple[str, str]]:
    """The newest complete table that `cofuse status --watch` wrote (tables end with a blank
    line when stdout is not a terminal)."""
    tables = path.read_text(errors="replace").split("\n\n")
    return rows(tables[-2]) if len(tables) > 1 else {}


def test_status_lists_every_live_service_with_its_counters_and_marks_hung_and_dead_ones(
        router, launch, session, tmp_path):
    calibrate = launch("calibrate", "--state", tmp_path / "calibration.json", "--connect",
                       router.endpoint, "--site-config", SITE_FILE, "--health-period", "0.5")
    imu = launch("sim-imu", "--node", "mn1a", "--scenario", "paper-2d", "--port",
                 f"pty:{tmp_path / 'imu'}", "--connect", router.endpoint, "--site-config",
                 SITE_FILE, "--health-period", "0.5")
    for service, instance, process in (("calibrate", "main", calibrate),
                                       ("sim-imu", "mn1a", imu)):
        assert wait_alive(session, keys.alive(SITE, service, instance), 30), process.output()
    assert wait_health(session, SITE, "sim-imu", "mn1a",
                       lambda c: c.get("samples_written", 0) > 0, 15), imu.output()

    once = status(router)
    assert once.returncode == 0, once.stdout + once.stderr
    table = rows(once.stdout)
    assert set(table) == {"router/main", "calibrate/main", "sim-imu/mn1a"}, once.stdout
    assert all(state == "alive" for state, _ in table.values()), once.stdout
    assert "transports_open=" in table["router/main"][1]
    assert re.search(r"\bsamples_written=[1-9]", table["sim-imu/mn1a"][1]), once.stdout
    assert f"site {SITE}: 3 service(s), all alive with fresh health" in once.stdout

    watch_out = tmp_path / "watch.stdout"
    with open(watch_out, "wb") as out:
        watch = subprocess.Popen([*COFUSE, "status", "--connect", router.endpoint,
                                  "--site-config", str(SITE_FILE), "--watch", "0.3", "--stale",
                                  "2", "--wait", "1"], stdout=out, stderr=subprocess.STDOUT,
                                 cwd=REPO)
    try:
        assert poll(lambda: last_table(watch_out).get("sim-imu/mn1a", ("",))[0] == "alive",
                    30), watch_out.read_text()

        # Hung: its token stays (the router notices only after its 10 s lease), its Health stops.
        os.kill(imu.pid, signal.SIGSTOP)
        hung = status(router, "--wait", "3")
        assert hung.returncode == 1, hung.stdout + hung.stderr
        assert rows(hung.stdout)["sim-imu/mn1a"][0] == "no health", hung.stdout
        assert rows(hung.stdout)["calibrate/main"][0] == "alive", hung.stdout
        assert "1 marked" in hung.stdout
        assert poll(lambda: last_table(watch_out).get("sim-imu/mn1a", ("",))[0] == "stale",
                    30), watch_out.read_text()

        # Killed: its token goes at once; the table keeps it, gone, with its last counters.
        imu.kill()
        table = poll(lambda: (t := last_table(watch_out)).get("sim-imu/mn1a", ("",))[0]
                     == "gone" and t, 30)
        assert table, watch_out.read_text()
        assert re.search(r"\bsamples_written=[1-9]", table["sim-imu/mn1a"][1]), table
        assert table["calibrate/main"][0] == "alive" and table["router/main"][0] == "alive"

        watch.send_signal(signal.SIGTERM)
        assert watch.wait(10) == 0
    finally:
        if watch.poll() is None:
            watch.kill()
            watch.wait(5)

    after = status(router)
    assert after.returncode == 0, after.stdout + after.stderr
    assert set(rows(after.stdout)) == {"router/main", "calibrate/main"}, after.stdout


def test_status_without_a_router_says_so():
    result = subprocess.run([*COFUSE, "status", "--connect", f"tcp/127.0.0.1:{free_port()}",
                             "--site-config", str(SITE_FILE)], capture_output=True, text=True,
                            cwd=REPO, timeout=60)
    assert result.returncode == 1
    assert "no Zenoh router answers at tcp/127.0.0.1:" in result.stderr
