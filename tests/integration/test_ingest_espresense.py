"""`cofuse ingest-espresense` against a real MQTT broker (amqtt, its own process on 127.0.0.1), a
real Zenoh router, the bridge as a process, and simulated ESPresense nodes publishing the
firmware's payloads for a device walking a known path:

- every report of a known device reaches Zenoh as an RssBatch of independent receivers on the
  right key, node ids mapped to reference nodes and device ids to mobile nodes, values intact;
- each class of malformed message is dropped and counted under its own name, and what follows
  still arrives;
- the broker killed and restarted on the same port: the bridge resumes within 5 s of the broker
  being back, and counts the reconnection;
- end to end (issue 8's acceptance): bridge → router → `cofuse fuse`, the fused track's mean error
  within 1.2× that of `cofuse track` on the same readings written as a recording.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from cofuse.services.record.sites import recording_site
from cofuse.shared import keys
from cofuse.shared.messages import Estimate, Health, PathLossModelMsg, RssBatch
from cofuse.shared.recording.model_file import format_model
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.recording.writer import RecordingWriter
from cofuse.shared.site import load_site

from .conftest import (
    REPO,
    Collector,
    Stopwatch,
    free_port,
    poll,
    stops_cleanly,
    wait_alive,
    wait_health,
)
from .espresense_sim import EspresenseNodes, MqttBroker, Node, Walk

pytestmark = pytest.mark.integration

SITE_FILE = REPO / "configs" / "site-espresense.toml"
DEVICE = "irk:00112233445566778899aabbccddeeff"
NODES = [Node("living_room", (0.0, 0.0), 1.0), Node("kitchen", (6.0, 0.0), 1.5),
         Node("hall", (12.0, 0.0), 2.0), Node("bedroom", (12.0, 8.0), 2.5),
         Node("office", (6.0, 8.0), 3.0), Node("bath", (0.0, 8.0), 1.2)]
RN_OF = {"living_room": "rn1", "kitchen": "kitchen", "hall": "rn3", "bedroom": "rn4",
         "office": "rn5", "bath": "rn6"}
NODE_OF = {DEVICE: ("walker", "tag"), "badge": ("visitor", "badge")}
ROOM_WALK = [(2.0, 2.0), (10.0, 2.0), (10.0, 6.0), (2.0, 6.0)]
SITE_NAME, SERVICE, GATEWAY = "home", "ingest-espresense", "espresense"
MODEL = dict(A=-59.0, n=2.2, sigma=3.0)  # the simulated nodes' log-distance model
RESUME_S = 5.0


@pytest.fixture
def broker(tmp_path):
    broker = MqttBroker(tmp_path, free_port())
    broker.start()
    yield broker
    broker.kill()


@pytest.fixture
def nodes(broker):
    simulated = EspresenseNodes(broker.port, NODES, DEVICE, Walk(ROOM_WALK, 0.5, time.time_ns()),
                                sigma=MODEL["sigma"], rssi_1m=MODEL["A"], exponent=MODEL["n"],
                                extra_devices=("apple:1005:9-26",))
    yield simulated
    simulated.stop()


def start_bridge(launch, router, broker):
    return launch(SERVICE, "--mqtt", broker.url, "--site-config", SITE_FILE, "--connect",
                  router.endpoint, "--health-period", "0.2")


def readings(batches: list[RssBatch]) -> list[tuple[int, str, str, str, float]]:
    """(t_ns, formation, node, rn, rss_dbm) of every reading in `batches`."""
    return [(t, b.formation, b.node, rn, rss) for b in batches
            for t, rn, rss in zip(b.reading_times(), b.rn, b.rss_dbm, strict=True)]


def match(got: list[tuple], sent: list) -> tuple[list[tuple], list]:
    """Pair each reading with a distinct report it came from (same mapped device, node and
    value, received within 5 s after it was sent): (readings without a report, reports without
    a reading)."""
    unmatched = list(sent)
    strays = []
    for t_ns, formation, node, rn, value in got:
        report = next((s for s in unmatched
                       if NODE_OF[s.device_id] == (formation, node) and RN_OF[s.node_id] == rn
                       and s.rssi == value and s.t_ns <= t_ns <= s.t_ns + 5_000_000_000), None)
        if report is None:
            strays.append((t_ns, formation, node, rn, value))
        else:
            unmatched.remove(report)
    return strays, unmatched


def wait_until_bridged(nodes: EspresenseNodes, collector: Collector, timeout: float = 60.0):
    """Publish real reports of the walking device until one comes out of the bridge: from then
    on the bridge is subscribed. Returns how many reports had been sent by then. (A bridge
    starting on a loaded 2-core machine can take half a minute to import and connect.)"""
    node = NODES[0]

    def arrived():
        nodes.publish(DEVICE, node.node_id, nodes.rssi(node, time.time_ns()))
        return collector.wait_for(lambda got: any(b.node == "tag" for b in got), 0.1)

    assert poll(arrived, timeout), "the bridge never published a reading"
    return len(nodes.sent_snapshot())


def test_reports_of_known_devices_arrive_mapped_and_intact(router, session, launch, broker, nodes):
    rss = Collector(session, keys.rss(SITE_NAME), RssBatch)
    bridge = start_bridge(launch, router, broker)
    assert wait_alive(session, keys.alive(SITE_NAME, SERVICE, GATEWAY), 60), bridge.output()
    ready = wait_until_bridged(nodes, rss)
    nodes.publish("badge", "kitchen", -71.25)
    nodes.start()
    assert poll(lambda: len(nodes.sent_snapshot()) > ready + 80, 60), "the nodes stopped sending"
    nodes.stop()
    sent = nodes.sent_snapshot()
    known = [s for s in sent if s.device_id in NODE_OF]
    unknown = len(sent) - len(known)
    health = wait_health(session, SITE_NAME, SERVICE, GATEWAY,
                         lambda c: c["mqtt_messages"] >= len(sent) - ready, timeout=30)
    assert health is not None, bridge.output()
    # Every report sent once the bridge was subscribed arrives; none arrives twice or altered.
    after = [s for s in sent[ready:] if s.device_id in NODE_OF]
    got = rss.wait_for(lambda b: not match(readings(b), after)[1] and readings(b), 30)
    assert got, f"{len(match(readings(rss.snapshot()), after)[1])} of {len(after)} reports " \
                f"did not arrive\n{bridge.output()}"
    strays, _ = match(got, known)
    assert not strays, f"readings that no report explains: {strays[:5]}"
    assert ("visitor", "badge", "kitchen", -71.25) in [r[1:] for r in got]
    # Independent receivers, published per formation on this bridge's key, in time order per key.
    snapshot = rss.snapshot()
    assert all(b.beacon_seq is None and b.gateway == GATEWAY for b in snapshot)
    for key in set(rss.keys):
        batches = [b for b, k in zip(snapshot, rss.keys) if k == key]
        assert key == keys.rss(SITE_NAME, batches[0].formation, GATEWAY)
        times = [t for t, *_ in readings(batches)]
        assert times == sorted(times)
    assert wait_health(session, SITE_NAME, SERVICE, GATEWAY,
                       lambda c: c["unknown_device"] == unknown and c["readings"] >= len(got),
                       timeout=30), bridge.output()
    stops_cleanly(bridge)


def test_each_malformed_class_is_dropped_and_counted_and_later_reports_arrive(
        router, session, launch, broker, nodes):
    rss = Collector(session, keys.rss(SITE_NAME), RssBatch)
    bridge = start_bridge(launch, router, broker)
    wait_until_bridged(nodes, rss)
    good = {"rssi": -70.0, "rssi@1m": -59, "id": DEVICE}
    device_topic = f"espresense/devices/{DEVICE}/living_room"
    bad = {
        "bad_topic": ("espresense/devices//living_room", json.dumps(good)),
        "oversized_payload": (device_topic, json.dumps(good | {"name": "x" * 5000})),
        "empty_payload": (device_topic, b""),
        "unknown_device": ("espresense/devices/tv:samsung/living_room", json.dumps(good)),
        "unknown_node": (f"espresense/devices/{DEVICE}/garage", json.dumps(good)),
        "bad_json": (device_topic, b'{"rssi": -70'),
        "missing_rssi": (device_topic, json.dumps({"distance": 2.0, "id": DEVICE})),
        "non_numeric_rssi": (device_topic, json.dumps(good | {"rssi": "-70"})),
        "non_finite_rssi": (device_topic, b'{"rssi": NaN}'),
        "out_of_range_rssi": (device_topic, json.dumps(good | {"rssi": 12.0})),
    }
    for topic, payload in bad.values():
        assert nodes.client.publish(topic, payload).rc == 0
    nodes.publish(DEVICE, "office", -66.66)
    assert rss.wait_for(lambda b: any(r[3:] == ("rn5", -66.66) for r in readings(b)), 30), \
        bridge.output()
    health = wait_health(session, SITE_NAME, SERVICE, GATEWAY,
                         lambda c: all(c.get(reason, 0) >= 1 for reason in bad), timeout=30)
    assert health is not None, bridge.output()
    assert {reason: health.counters[reason] for reason in bad} == dict.fromkeys(bad, 1)
    output = bridge.output()
    for reason in bad:
        assert output.count(f"dropped ({reason})") == 1, reason
    assert not any(r[4] == 12.0 or r[3] not in RN_OF.values() for r in readings(rss.snapshot()))
    code, _ = bridge.stop()
    assert code == 0, output


def test_the_bridge_resumes_within_5_s_of_a_restarted_broker(router, session, launch, broker,
                                                              nodes):
    rss = Collector(session, keys.rss(SITE_NAME), RssBatch)
    bridge = start_bridge(launch, router, broker)
    wait_until_bridged(nodes, rss)
    nodes.start()
    broker.kill()
    assert wait_health(session, SITE_NAME, SERVICE, GATEWAY,
                       lambda c: c["mqtt_disconnects"] >= 1, timeout=30), bridge.output()
    broker.start()
    back_ns, back = time.time_ns(), time.monotonic()
    took = Stopwatch(since=back)
    resumed = rss.wait_for(lambda b: any(t > back_ns for t, *_ in readings(b)), 60)
    took.stop()
    print(f"\nbridge resumed {took} after the broker was back")
    assert resumed and took.within(RESUME_S), \
        f"no reading within {RESUME_S} s of the broker's restart ({took})\n{bridge.output()}"
    assert wait_health(session, SITE_NAME, SERVICE, GATEWAY,
                       lambda c: c["mqtt_connects"] >= 2 and c["mqtt_disconnects"] >= 1,
                       timeout=30), bridge.output()
    assert bridge.process.poll() is None


WALK_S = 40.0
FUSED_OVER_OFFLINE = 1.2
TRUTH_PERIOD_NS = 100_000_000


@pytest.mark.timeout(240)
def test_fused_track_of_a_walking_device_is_as_good_as_offline_tracking(
        router, session, launch, broker, nodes, tmp_path):
    """Issue 8's acceptance: bridge → router → `cofuse fuse`; the same readings (what came out of
    the bridge) written as a recording and run through `cofuse track`: the live mean error is
    within 1.2× the offline one."""
    model = PathLossModelMsg(t_ns=1, kind="log", A=MODEL["A"], n=MODEL["n"],
                             sigma=MODEL["sigma"], n_samples=1000, residual_sigma=MODEL["sigma"],
                             fitted_at_ns=1)
    model_file = tmp_path / "model.json"
    model_file.write_text(format_model(model) + "\n")
    rss = Collector(session, keys.rss(SITE_NAME), RssBatch)
    estimates = Collector(session, keys.estimate(SITE_NAME, "walker"), Estimate)
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE, "--model",
                   model_file, "--formation", "walker", "--health-period", "0.2")
    assert wait_alive(session, keys.alive(SITE_NAME, "fuse", "main"), 60), fuser.output()
    bridge = start_bridge(launch, router, broker)
    ready = wait_until_bridged(nodes, rss)
    nodes.start()
    started = time.monotonic()
    assert not poll(lambda: bridge.process.poll() is not None or fuser.process.poll() is not None,
                    WALK_S), f"{bridge.output()}\n{fuser.output()}"
    nodes.stop()
    after = [s for s in nodes.sent_snapshot()[ready:] if s.device_id == DEVICE]
    assert rss.wait_for(lambda b: not match(readings(b), after)[1], 30), \
        f"{len(match(readings(rss.snapshot()), after)[1])} of {len(after)} reports did not " \
        f"arrive\n{bridge.output()}"
    fuse_health = Collector(session, keys.health(SITE_NAME, "fuse", "main"), Health)
    stopped_ns = time.time_ns()
    code, _ = fuser.stop()  # fuses what it holds, publishes its last Health, exits
    assert code == 0, fuser.output()
    final = fuse_health.wait_for(lambda h: next((m for m in h if m.t_ns >= stopped_ns), None), 30)
    assert final, fuser.output()
    live = estimates.snapshot()
    assert len(live) >= WALK_S, f"{len(live)} estimates in {time.monotonic() - started:.0f} s\n" \
                                f"{fuser.output()}"

    # The same readings as a recording (docs/recording-format.md), truth on the same clock.
    rec = tmp_path / "rec"
    live_site = load_site(SITE_FILE)
    batches = [b for b in rss.snapshot() if b.formation == "walker"]
    with RecordingWriter(rec, recording_site(live_site, "ingest-espresense test"),
                         model=model) as writer:
        for t_ns, _, node, rn, value in sorted(readings(batches)):
            writer.write_rss(t_ns, rn, node, value)
        first, last = batches[0].reading_times()[0], batches[-1].t_ns
        for t_ns in range(first - TRUTH_PERIOD_NS, last + 2 * TRUTH_PERIOD_NS, TRUTH_PERIOD_NS):
            writer.write_truth(t_ns, "walker", list(nodes.truth(t_ns)))
    report_file = tmp_path / "report.json"
    track = launch("track", rec, "--json", report_file)
    assert track.wait(120) == 0, track.output()
    offline = json.loads(report_file.read_text())["mean_error_m"]

    truth = load_recording(rec).truth["walker"]
    t = np.array([e.t_ns for e in live], dtype=np.int64)
    errors = np.linalg.norm(np.array([e.position for e in live]) - truth.at(t, 1_000_000_000),
                            axis=1)
    fused = float(np.nanmean(errors))
    print(f"\n{len(readings(batches))} readings bridged; live fuser: {len(live)} estimates, mean "
          f"error {fused:.3f} m; cofuse track on the same readings: {offline:.3f} m; the "
          f"fuser's counters: {final.counters}")
    assert fused <= FUSED_OVER_OFFLINE * offline, (fused, offline)
