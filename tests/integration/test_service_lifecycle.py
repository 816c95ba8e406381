"""Every hardware-side service as a real process: a malformed site file exits 2 naming the key;
SIGTERM exits 0 within 2 s; a session whose FIFO channel is full closes at once; the simulators
drive ingest and attitude end to end."""

from __future__ import annotations

import math
import subprocess
import sys
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from cofuse.shared import keys
from cofuse.shared.messages import AttitudeSample, GroundTruth, RssBatch
from cofuse.shared.site import load_site

from .conftest import SITE_FILE, Collector, free_port, stops_cleanly, wait_alive, wait_health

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
        stops_cleanly(process, service)
    stops_cleanly(router.service)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_service_waiting_for_an_absent_router_stops_on_a_signal(launch, tmp_path, signum):
    service = launch("attitude", "--node", "mn1a", "--port", "loop://", "--site-config",
                     SITE_FILE, "--connect", "tcp/127.0.0.1:9")
    assert service.wait(1.5) is None, service.output()
    stops_cleanly(service, signum=signum)


def test_simulators_drive_ingest_and_attitude_end_to_end(router, session, launch, tmp_path):
    common = ["--site-config", SITE_FILE, "--connect", router.endpoint, "--formations", "2",
              "--epoch", str(time.time())]
    connect = ["--site-config", SITE_FILE, "--connect", router.endpoint]
    coordinator_link, imu_link = tmp_path / "gw0", tmp_path / "imu-mn2a"
    batches = Collector(session, keys.rss(SITE.site), RssBatch)
    truth = Collector(session, keys.truth(SITE.site), GroundTruth)
    attitude = Collector(session, keys.attitude(SITE.site, "cart2", "mn2a"), AttitudeSample)
    launch("sim-coordinator", "--scenario", "paper-2d", "--port", f"pty:{coordinator_link}",
           "--health-period", "0.5", *common)
    launch("sim-imu", "--node", "mn2a", "--scenario", "paper-2d", "--port", f"pty:{imu_link}",
           *common)
    launch("ingest", "--gateway", "gw0", "--port", coordinator_link, *connect)
    launch("attitude", "--node", "mn2a", "--port", imu_link, *connect)

    def two_seconds_of_beacons(got):
        per_node = {}
        for batch in got:
            per_node.setdefault(batch.node, []).append(batch)
        return per_node if len(per_node) == 4 and all(
            b[-1].t_ns - b[0].t_ns >= 2e9 for b in per_node.values()) else None

    per_node = batches.wait_for(two_seconds_of_beacons, 60)
    assert per_node is not None, [b.node for b in batches.snapshot()]
    health = wait_health(session, SITE.site, "sim-coordinator", "gw0", lambda c: True)
    assert health is not None
    skipped = health.counters.get("late_beacons", 0)  # beacons it missed, behind real time
    for node, got in per_node.items():
        seqs = [b.beacon_seq for b in got]
        assert seqs == sorted(set(seqs)), f"{node}: beacons out of order or repeated: {seqs}"
        # 10 Hz in message time: the beacon period in ingest's stamps, fitted over every beacon,
        # so that a reading delayed on a loaded machine moves it little.
        period_s = np.polyfit(seqs, [(b.t_ns - got[0].t_ns) / 1e9 for b in got], 1)[0]
        assert 1 / 11 <= period_s <= 1 / 9, f"{node}: {1 / period_s:.2f} beacons/s"
        assert seqs[-1] - seqs[0] + 1 - len(seqs) <= skipped, f"{node}: beacons lost: {seqs}"
    first = {}
    for t in sorted(truth.snapshot(), key=lambda t: t.t_ns):
        first.setdefault(t.formation, t)
    assert set(first) == {"cart1", "cart2"}
    # Formation 2 of 2 starts half a cycle ahead: at the far end of the corridor, walking back.
    assert first["cart2"].velocity[0] < 0 < first["cart1"].velocity[0]
    sample = attitude.wait_for(lambda got: got[-1] if got else None, 30)
    assert sample is not None
    # The truth of the same moment, not the latest: the two streams may lag differently.
    assert truth.wait_for(lambda got: any(t.formation == "cart2" and t.t_ns >= sample.t_ns
                                          for t in got), 30)
    same_time = min((t for t in truth.snapshot() if t.formation == "cart2"),
                    key=lambda t: abs(t.t_ns - sample.t_ns))
    assert abs(math.remainder(sample.yaw - same_time.yaw, 2 * math.pi)) < math.radians(1)


CLOSE_WITH_A_FULL_CHANNEL = """
import sys, threading, zenoh
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings
settings = ZenohSettings(connect=(sys.argv[1],))
key = "cofuse/lab/rss/cart1/mn1a"
seen, flooding = [], True
with zenoh.open(settings.to_config()) as flooder:
    def flood():
        publisher = flooder.declare_publisher(key)
        while flooding:
            publisher.put(b"x" * 64)
    with ServiceRuntime(settings, "lab", "test", "main", Counters()) as runtime:
        runtime.channel_subscriber(key, 4)  # never drained
        counter = runtime.session.declare_subscriber(key, lambda sample: seen.append(1))
        thread = threading.Thread(target=flood)
        thread.start()
        while len(seen) < 4:  # the session got at least as many samples as the channel holds
            threading.Event().wait(0.01)
    print("closed")
    flooding = False
    thread.join()
"""


def test_a_service_with_a_full_channel_closes_its_session_without_waiting(router, tmp_path):
    # Zenoh's receive task waits for room in a full FIFO channel, and a session closed under it
    # used to wait for that task until the close timed out (10 s) and raised: the fuser stopped
    # during its start-up on a loaded machine then exited 1 or was killed. ServiceRuntime
    # undeclares its channel subscribers first.
    script = tmp_path / "close.py"
    script.write_text(CLOSE_WITH_A_FULL_CHANNEL)
    result = subprocess.run([sys.executable, str(script), router.endpoint], capture_output=True,
                            text=True, timeout=120)
    assert (result.returncode, result.stdout.strip()) == (0, "closed"), result.stderr


HANGS_IN_TEARDOWN = """
import sys, time
from cofuse.services import cli

class HangsWhenFreed:
    def __del__(self):
        time.sleep(600)  # as a native finalizer that never returns

kept = HangsWhenFreed()  # freed only by the interpreter's teardown of this module
sys.argv = ["cofuse", *sys.argv[1:]]
cli.entry()
"""


def test_a_service_process_exits_with_its_code_without_the_interpreters_teardown(tmp_path):
    # `cofuse status` without a router exits 1 at once; an object whose finalizer would hang
    # is left for the teardown, which a service process skips (services/cli.py entry).
    script = tmp_path / "teardown.py"
    script.write_text(HANGS_IN_TEARDOWN)
    result = subprocess.run(
        [sys.executable, str(script), "status", "--connect", f"tcp/127.0.0.1:{free_port()}",
         "--site-config", str(SITE_FILE)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, result.stderr
    assert "no Zenoh router answers" in result.stderr + result.stdout, result.stderr
