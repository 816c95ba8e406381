"""`cofuse ingest` against a real pty: malformed input is dropped and counted, what follows it
still arrives, and a pty replaced behind the same symlink is picked up again."""

from __future__ import annotations

import time

import pytest
import zenoh
from cofuse.shared import keys, mt
from cofuse.shared.messages import CalibrationSamples, RssBatch
from cofuse.shared.site import load_site

from .conftest import (
    SITE_FILE,
    Collector,
    Stopwatch,
    accepts,
    client_config,
    free_port,
    poll,
    stops_cleanly,
    wait_alive,
    wait_health,
)

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
MN = SITE.mobile_nodes[0]  # mn1a, host of cart1
PEER = SITE.mobile_nodes[1]  # mn1b
RN = SITE.reference_nodes
UNKNOWN_ADDRESS = 0x7777


def af_frame(seq: int, *, src: int = MN.address, cluster: int = mt.CLUSTER_MN_RSS,
             readings=None, extended: bool = False) -> bytes:
    if readings is None:
        readings = [(RN[0].address, -50), (RN[1].address, -60), (PEER.address, -30)]
    return mt.af_incoming_frame(mt.AfIncomingMsg(
        group_id=0, cluster_id=cluster, src_addr=src, src_endpoint=0x0A, dst_endpoint=0x0A,
        was_broadcast=0, link_quality=200, security_use=0, timestamp=seq, trans_seq=seq & 0xFF,
        data=mt.encode_rss_payload(seq, readings),
        mac_src_addr=src if extended else None, radius=7 if extended else None))


def start_ingest(launch, router, link) -> object:
    return launch("ingest", "--gateway", "gw0", "--port", link, "--site-config", SITE_FILE,
                  "--connect", router.endpoint, "--health-period", "0.2")


def test_malformed_input_is_dropped_counted_and_later_frames_arrive(router, session, launch,
                                                                    make_pty, tmp_path):
    link = tmp_path / "by-id" / "coordinator"
    pty = make_pty(link)
    batches = Collector(session, keys.rss(SITE.site), RssBatch)
    calibration = Collector(session, keys.calibration_samples(SITE.site, "gw0"),
                            CalibrationSamples)
    ingest = start_ingest(launch, router, link)
    assert wait_alive(session, keys.alive(SITE.site, "ingest", "gw0")), ingest.output()
    assert wait_health(session, SITE.site, "ingest", "gw0", lambda c: c.get("port_opened"))

    # Frame 1 split across three reads.
    first = af_frame(1)
    for piece in (first[:3], first[3:11], first[11:]):
        pty.write(piece)
        time.sleep(0.02)  # a gap the reader sees as separate reads, far below its frame timeout
    bad_fcs = bytearray(af_frame(90))
    bad_fcs[-1] ^= 0xFF
    pty.write(b"\x00\x13noise\x42" + af_frame(2, extended=True))  # garbage between frames
    pty.write(bytes(bad_fcs) + af_frame(3))
    pty.write(af_frame(91)[:14] + af_frame(4, extended=True))  # truncated frame
    pty.write(af_frame(92, cluster=0x0006) + af_frame(5))  # unknown cluster (ZCL on/off)
    pty.write(af_frame(93, src=UNKNOWN_ADDRESS) + af_frame(6))  # unknown sender
    pty.write(af_frame(7, readings=[(RN[2].address, -55), (UNKNOWN_ADDRESS, -40)]))
    pty.write(b"\xfe\xfb\x44\x81" + af_frame(8))  # LEN 251: oversized
    pty.write(af_frame(9, readings=[(RN[3].address, 0), (RN[4].address, -125),
                                    (RN[5].address, -70)]))
    pty.write(af_frame(10, src=RN[0].address, cluster=mt.CLUSTER_RN_RSS,
                       readings=[(RN[1].address, -52), (RN[2].address, -61)]))

    seqs = batches.wait_for(lambda got: [b.beacon_seq for b in got]
                            if any(b.beacon_seq == 9 for b in got) else None, 30)
    assert seqs == [1, 2, 3, 4, 5, 6, 7, 8, 9], ingest.output()
    first_batch = batches.snapshot()[0]
    assert first_batch.formation == "cart1" and first_batch.node == MN.name
    assert first_batch.rn == [RN[0].name, RN[1].name] and first_batch.rss_dbm == [-50.0, -60.0]
    assert first_batch.peer == [PEER.name] and first_batch.peer_rss_dbm == [-30.0]
    assert batches.keys[0] == keys.rss(SITE.site, "cart1", "gw0")
    seventh = batches.snapshot()[6]
    assert seventh.rn == [RN[2].name]  # the unknown address's reading was dropped
    ninth = batches.snapshot()[8]
    assert ninth.rn == [RN[5].name]  # neither 0 dBm nor -125 dBm is a reading

    samples = calibration.wait_for(lambda got: got[0] if got else None, 30)
    assert samples is not None
    assert samples.rx == [RN[0].name, RN[0].name] and samples.tx == [RN[1].name, RN[2].name]
    assert samples.distance_m == pytest.approx([5.0, 8.0])  # rn01 (0,0) to (0,5) and (8,0)

    health = wait_health(session, SITE.site, "ingest", "gw0",
                         lambda c: c.get("published_rss", 0) >= 9, 30)
    assert health is not None
    counters = health.counters
    assert counters["bad_fcs"] == 1
    assert counters["truncated"] == 1
    assert counters["oversize"] == 1
    assert counters["unknown_cluster"] == 1
    assert counters["unknown_address"] == 2  # the unknown sender and the unknown reading
    assert counters["out_of_range_rss"] == 2
    assert counters["garbage_bytes"] >= 8
    assert counters["published_calibration"] == 1
    assert counters["frames"] >= 12


def test_pty_replaced_behind_the_same_symlink_is_recovered_within_2_s(router, session, launch,
                                                                      make_pty, tmp_path):
    link = tmp_path / "by-id" / "coordinator"
    pty = make_pty(link)
    batches = Collector(session, keys.rss(SITE.site, "cart1", "gw0"), RssBatch)
    ingest = start_ingest(launch, router, link)
    assert wait_alive(session, keys.alive(SITE.site, "ingest", "gw0")), ingest.output()

    def keep_writing(port, seq, timeout) -> Stopwatch | None:
        """Write beacon `seq` every 20 ms until it arrives; how long it took, or None."""
        took = Stopwatch()
        arrived = poll(lambda: port.write(af_frame(seq)) and any(
            b.beacon_seq == seq for b in batches.snapshot()), timeout)
        return took.stop() if arrived else None

    assert keep_writing(pty, 1, 30) is not None, ingest.output()
    pty.close()  # the dongle is unplugged: its tty disappears, the symlink goes with it
    replacement = make_pty(link)  # plugged in again: a new tty behind the same name
    recovered = keep_writing(replacement, 2, 30)
    assert recovered is not None and recovered.within(2.0), f"{recovered}\n{ingest.output()}"
    health = wait_health(session, SITE.site, "ingest", "gw0",
                         lambda c: c.get("port_opened", 0) >= 2, 30)
    assert health is not None and health.counters["port_lost"] >= 1


def test_ingest_started_before_the_router_waits_for_it(launch, make_pty, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    link = tmp_path / "coordinator"
    make_pty(link)
    ingest = launch("ingest", "--gateway", "gw0", "--port", link, "--site-config", SITE_FILE,
                    "--connect", endpoint)
    assert ingest.wait(1.5) is None, ingest.output()  # still waiting, not dead
    router = launch("router", "--listen", endpoint, "--site-config", SITE_FILE)
    assert poll(lambda: accepts(port), 20), router.output()
    with zenoh.open(client_config(endpoint)) as session:
        assert wait_alive(session, keys.alive(SITE.site, "ingest", "gw0")), ingest.output()
    stops_cleanly(ingest)
