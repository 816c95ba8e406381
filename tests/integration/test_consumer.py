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
    assert poll(link.exists, 15)
    launch("ingest", "--gateway", "gw0", "--port", link, *connect)
    launch("calibrate", "--state", tmp_path / "model.json", "--min-samples", "60", *connect)
    fuser = launch("fuse", *connect)
    assert estimates.wait_for(lambda m: {e.formation for e in m} == {"cart1", "cart2"}, 30), \
        fuser.output()

    result = subprocess.run([sys.executable, CONSUMER, "--connect", router.endpoint, "--site",
                             SITE.site, "--duration", "1.5"], capture_output=True, text=True,
                            timeout=30, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) >= 20, result.stdout  # 1.5 s of two formations at 10 Hz
    published = {(e.t_ns, e.formation): e for e in estimates.snapshot()}
    for line in lines:
        match = LINE.match(line)
        assert match, line
        t_ns, formation = int(match[1]), match[2]
        estimate = published[(t_ns, formation)]
        formation_nodes = SITE.formation_by_name[formation].nodes
        assert [match[5], match[8]] == formation_nodes == estimate.node
        printed = [[float(match[3]), float(match[4])], [float(match[6]), float(match[7])],
                   [float(match[9]), float(match[10])]]
        expected = [estimate.position, *estimate.node_position]
        for shown, value in zip(printed, expected):
            assert shown == pytest.approx(value, abs=0.005 + 1e-9)
        assert -1.0 <= printed[0][0] <= 33.0 and -1.0 <= printed[0][1] <= 6.0  # in the corridor
