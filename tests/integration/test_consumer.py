"""examples/consumer.py (no cofuse import) against a live pipeline: simulated coordinator on a
pty → ingest → calibrate → fuse. What it prints must be the estimates the fuser published."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import pytest
from cofuse.shared import keys
from cofuse.shared.messages import Estimate
from cofuse.shared.site import load_site

from .conftest import REPO, SITE_FILE, Collector, poll

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
CONSUMER = REPO / "examples" / "consumer.py"
NUMBER = r"-?\d+\.\d\d"
POINT = rf"\(({NUMBER}), ({NUMBER})\)"
LINE = re.compile(rf"^(\d+) (\S+) host={POINT} (\S+)={POINT} (\S+)={POINT}$")


def test_the_consumer_example_prints_the_pipeline_positions(launch, router, session, tmp_path):
    connect = ["--site-config", SITE_FILE, "--connect", router.endpoint]
    link = tmp_path / "gw0"
    estimates = Collector(session, keys.estimate(SITE.site), Estimate)
    launch("sim-coordinator", "--scenario", "paper-2d", "--port", f"pty:{link}", "--formations",
           "2", "--epoch", str(time.time()), *connect)
    assert poll(link.exists, 60)
    launch("ingest", "--gateway", "gw0", "--port", link, *connect)
    launch("calibrate", "--state", tmp_path / "model.json", "--min-samples", "60", *connect)
    fuser = launch("fuse", *connect)
    assert estimates.wait_for(lambda m: {e.formation for e in m} == {"cart1", "cart2"}, 60), \
        fuser.output()

    result = subprocess.run([sys.executable, CONSUMER, "--connect", router.endpoint, "--site",
                             SITE.site, "--duration", "3"], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    matches = [LINE.match(line) for line in lines]
    assert all(matches), [line for line, match in zip(lines, matches) if not match]
    printed_times: dict[str, list[int]] = {}
    for match in matches:
        printed_times.setdefault(match[2], []).append(int(match[1]))
    # This test's own subscription may get the last of them a little after the consumer did.
    assert estimates.wait_for(lambda m: {(f, t) for f, ts in printed_times.items() for t in ts}
                              <= {(e.formation, e.t_ns) for e in m}, 30), result.stdout
    published = {(e.t_ns, e.formation): e for e in estimates.snapshot()}
    for formation in ("cart1", "cart2"):
        times = printed_times.get(formation, [])
        assert len(times) >= 10, result.stdout  # a second of 10 Hz estimates in 3 s
        # Each formation's estimates in their order, and none left out between the first and
        # the last it printed (the fuser publishes each formation on its own key).
        assert times == sorted(t for t, f in published if f == formation
                               and times[0] <= t <= times[-1]), (formation, times)
    for match in matches:
        t_ns, formation = int(match[1]), match[2]
        estimate = published[(t_ns, formation)]
        formation_nodes = SITE.formation_by_name[formation].nodes
        assert [match[5], match[8]] == formation_nodes == estimate.node
        printed = [[float(match[3]), float(match[4])], [float(match[6]), float(match[7])],
                   [float(match[9]), float(match[10])]]
        expected = [estimate.position, *estimate.node_position]
        # What the fuser published, to the printed two decimals (how close those estimates are
        # to the truth is the fuser's business: the first ones, on a 60-reading model, can be
        # metres off, and 7.2 m across a 5 m corridor was seen on a loaded machine).
        for shown, value in zip(printed, expected):
            assert shown == pytest.approx(value, abs=0.005 + 1e-9)
