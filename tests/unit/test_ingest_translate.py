"""FrameTranslator: each drop rule, and the messages built from good frames."""

from pathlib import Path

import pytest
from cofuse.services.ingest.translate import FrameTranslator
from cofuse.shared import mt
from cofuse.shared.messages import CalibrationSamples, RssBatch
from cofuse.shared.service import Counters
from cofuse.shared.site import load_site

SITE = load_site(Path(__file__).resolve().parents[2] / "configs" / "site.toml")
RN = SITE.reference_nodes
MN1A, MN1B, MN2A = (SITE.mn_by_address[a] for a in (0x0211, 0x0212, 0x0221))


def frame(src, readings, cluster=mt.CLUSTER_MN_RSS, seq=5):
    data = mt.encode_af_incoming_msg(mt.AfIncomingMsg(
        0, cluster, src, 10, 10, 0, 255, 0, 0, 0, mt.encode_rss_payload(seq, readings)))
    return mt.MtFrame(mt.CMD0_AF_AREQ, mt.CMD1_AF_INCOMING_MSG, data)


@pytest.fixture
def translator():
    return FrameTranslator(SITE, "gw0", Counters())


def test_rss_batch_maps_addresses(translator):
    message = translator.translate(frame(MN1A.address, [(RN[0].address, -40), (MN1B.address, -30)]), 7)
    assert message == RssBatch(t_ns=7, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=5,
                               rn=["rn01"], rss_dbm=[-40.0], peer=["mn1b"], peer_rss_dbm=[-30.0])


def test_calibration_samples_get_surveyed_distances(translator):
    message = translator.translate(frame(RN[3].address, [(RN[0].address, -60)], mt.CLUSTER_RN_RSS), 7)
    assert isinstance(message, CalibrationSamples)
    assert (message.tx, message.rx) == (["rn01"], ["rn04"])
    assert message.distance_m == [pytest.approx((8 ** 2 + 5 ** 2) ** 0.5)]


@pytest.mark.parametrize("mt_frame, reason", [
    (mt.MtFrame(0x41, 0x80, b"\x00"), "other_command"),
    (mt.MtFrame(mt.CMD0_AF_AREQ, mt.CMD1_AF_INCOMING_MSG, b"\x00" * 5), "malformed_af"),
    (frame(MN1A.address, [(RN[0].address, -40)], cluster=0x0402), "unknown_cluster"),
    (frame(0x7777, [(RN[0].address, -40)]), "unknown_address"),
    (frame(RN[0].address, [(RN[1].address, -40)]), "wrong_sender"),
    (frame(MN1A.address, [(RN[1].address, -40)], cluster=mt.CLUSTER_RN_RSS), "wrong_sender"),
    (frame(MN1A.address, [(MN2A.address, -40)]), "foreign_peer"),
    (frame(MN1A.address, [(MN1A.address, -40)]), "foreign_peer"),
    (frame(MN1A.address, [(RN[0].address, 0)]), "out_of_range_rss"),
    (frame(MN1A.address, []), "empty_batch"),
    (frame(RN[0].address, [(RN[0].address, -30)], cluster=mt.CLUSTER_RN_RSS), "coincident_nodes"),
])
def test_drops_are_counted_by_reason(translator, mt_frame, reason):
    assert translator.translate(mt_frame, 1) is None
    assert translator.counters[reason] >= 1


def test_malformed_payload(translator):
    data = mt.encode_af_incoming_msg(mt.AfIncomingMsg(
        0, mt.CLUSTER_MN_RSS, MN1A.address, 10, 10, 0, 255, 0, 0, 0, b"\x02\x00\x00\x00"))
    assert translator.translate(mt.MtFrame(0x44, 0x81, data), 1) is None
    assert translator.counters["malformed_payload"] == 1
