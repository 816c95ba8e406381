"""Every hardware-side service as a real process: a malformed site file exits 2 naming the key;
SIGTERM exits 0 within 2 s; the simulators drive ingest and attitude end to end."""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import pytest
from cofuse.shared import keys
from cofuse.shared.messages import AttitudeSample, GroundTruth, RssBatch
from cofuse.shared.site import load_site

from .conftest import SITE_FILE, Collector, wait_alive

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
GOOD = SITE_FILE.read_text()


def _broken(replace: str, by: str) -> str:
    assert replace in GOOD
    return GOOD.replace(replace, by, 1)


MISTAKES = {
    "unknown key": (_broken('dim = 2\n', 'dim = 2\ncolour = "red"\n'), "unknown field `colour`"),
    "wrong type": (_broken('address = 0x0103', 'address = "0x0103"'),
                   "$.reference_nodes[2].address"),
    "missing RN position": (_broken('address = 0x0103\nposition = [8.0, 0.0]\n',
                                    'address = 0x0103\n'),
                            "missing required field `position` - at `$.reference_nodes[2]`"),
    "duplicate address": (_broken('address = 0x0212', 'address = 0x0101'),
                          "$.mobile_nodes[1].address"),
    "missing address": (_broken('address = 0x0212\n', ''),
                        "`$.mobile_nodes[1].address` is missing: cofuse ingest needs the radio "
                        "address of 'mn1b'"),
}


def _service_args(name: str, site: Path, tmp_path: Path) -> list[str]:
    link = str(tmp_path / "port")
    return {
        "ingest": ["ingest", "--gateway", "gw0", "--port", "loop://"],
        "attitude": ["attitude", "--node", "mn1a", "--port", "loop://"],
        "sim-coordinator": ["sim-coordinator", "--scenario", "paper-2d", "--port", f"pty:{link}"],
        "sim-imu": ["sim-imu", "--node", "mn1a", "--scenario", "paper-2d", "--port",
                    f"pty:{link}"],
        "router": ["router", "--listen", "tcp/127.0.0.1:1"],
    }[name] + ["--site-config", str(site)]


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_malformed_site_file_makes_ingest_exit_2_naming_the_key(launch, tmp_path, mistake):
    text, fragment = MISTAKES[mistake]
    site = tmp_path / "site.toml"
    site.write_text(text)
    service = launch(*_service_args("ingest", site, tmp_path))
    assert service.wait(20) == 2, service.output()
    assert fragment in service.output() and str(site) in service.output()


@pytest.mark.parametrize("name", ["attitude", "sim-coordinator", "sim-imu", "router"])
def test_every_service_exits_2_on_a_malformed_site_file(launch, tmp_path, name):
    text, fragment = MISTAKES["missing RN position"]
    site = tmp_path / "site.toml"
    site.write_text(text)
    service = launch(*_service_args(name, site, tmp_path))
    assert service.wait(20) == 2, service.output()
    assert fragment in service.output()


def test_sim_coordinator_exits_2_naming_a_simulated_node_without_an_address(launch, tmp_path):
    site = tmp_path / "site.toml"
    site.write_text(_broken('address = 0x0221\n', ''))  # mn2a, of cart2
    service = launch("sim-coordinator", "--scenario", "paper-2d", "--port",
                     f"pty:{tmp_path / 'port'}", "--formations", "2", "--site-config", str(site))
    assert service.wait(20) == 2, service.output()
    assert ("`$.mobile_nodes[2].address` is missing: cofuse sim-coordinator needs the radio "
            "address of 'mn2a'") in service.output()


def test_unknown_gateway_names_the_key(launch, tmp_path):
    service = launch("ingest", "--gateway", "gw9", "--port", "loop://",
                     "--site-config", SITE_FILE)
    assert service.wait(20) == 2
    assert "$.gateways" in service.output() and "gw9" in service.output()


def test_sigterm_stops_every_service_within_2_s(router, session, launch, tmp_path):
    common = ["--site-config", SITE_FILE, "--connect", router.endpoint]
    coordinator_link, imu_link = tmp_path / "gw0", tmp_path / "imu-mn1a"
    services = {
        ("sim-coordinator", "gw0"): launch("sim-coordinator", "--scenario", "paper-2d",
                                           "--port", f"pty:{coordinator_link}", *common),
        ("sim-imu", "mn1a"): launch("sim-imu", "--node", "mn1a", "--scenario", "paper-2d",
                                    "--port", f"pty:{imu_link}", *common),
        ("ingest", "gw0"): launch("ingest", "--gateway", "gw0", "--port", coordinator_link,
                                  *common),
        ("attitude", "mn1a"): launch("attitude", "--node", "mn1a", "--port", imu_link, *common),
    }
    for (service, instance), process in services.items():
        assert wait_alive(session, keys.alive(SITE.site, service, instance)), process.output()
    for (service, _), process in services.items():
        code, seconds = process.stop()
        assert code == 0 and seconds < 2.0, f"{service}: exit {code} after {seconds:.2f} s"
    code, seconds = router.service.stop()
    assert code == 0 and seconds < 2.0, f"router: exit {code} after {seconds:.2f} s"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_service_waiting_for_an_absent_router_stops_on_a_signal(launch, tmp_path, signum):
    service = launch("attitude", "--node", "mn1a", "--port", "loop://", "--site-config",
                     SITE_FILE, "--connect", "tcp/127.0.0.1:9")
    assert service.wait(1.5) is None, service.output()
    code, seconds = service.stop(signum=signum)
    assert code == 0 and seconds < 2.0


def test_simulators_drive_ingest_and_attitude_end_to_end(router, session, launch, tmp_path):
    common = ["--site-config", SITE_FILE, "--connect", router.endpoint, "--formations", "2",
              "--epoch", str(time.time())]
    connect = ["--site-config", SITE_FILE, "--connect", router.endpoint]
    coordinator_link, imu_link = tmp_path / "gw0", tmp_path / "imu-mn2a"
    batches = Collector(session, keys.rss(SITE.site), RssBatch)
    truth = Collector(session, keys.truth(SITE.site), GroundTruth)
    attitude = Collector(session, keys.attitude(SITE.site, "cart2", "mn2a"), AttitudeSample)
    launch("sim-coordinator", "--scenario", "paper-2d", "--port", f"pty:{coordinator_link}",
           *common)
    launch("sim-imu", "--node", "mn2a", "--scenario", "paper-2d", "--port", f"pty:{imu_link}",
           *common)
    launch("ingest", "--gateway", "gw0", "--port", coordinator_link, *connect)
    launch("attitude", "--node", "mn2a", "--port", imu_link, *connect)

    def two_seconds_of_beacons(got):
        per_node = {}
        for batch in got:
            per_node.setdefault(batch.node, []).append(batch.t_ns)
        return per_node if len(per_node) == 4 and all(
            t[-1] - t[0] >= 2e9 for t in per_node.values()) else None

    per_node = batches.wait_for(two_seconds_of_beacons, 15)
    assert per_node is not None, [b.node for b in batches.snapshot()]
    for node, times in per_node.items():
        rate = (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
        assert 9.0 <= rate <= 11.0, f"{node}: {rate:.2f} beacons/s"
    assert {t.formation for t in truth.snapshot()} == {"cart1", "cart2"}
    latest = {t.formation: t for t in truth.snapshot()}
    # Formation 2 of 2 starts half a cycle ahead: at the far end of the corridor, walking back.
    assert latest["cart2"].velocity[0] < 0 < latest["cart1"].velocity[0]
    sample = attitude.wait_for(lambda got: got[-1] if got else None, 5)
    assert sample is not None
    assert abs(math.remainder(sample.yaw - latest["cart2"].yaw, 2 * math.pi)) < math.radians(1)
