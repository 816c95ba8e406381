"""The transport-only relay's logic (services/bench/relay.py): an Estimate-sized message per
complete coordinator round, released when a fuser would release it (every node's attitude at or
after the round's time), never for a round that lost a node's batch."""

from __future__ import annotations

from cofuse.services.bench.relay import Relay
from cofuse.shared.messages import AttitudeSample, Estimate, RssBatch, decode, encode
from cofuse.shared.site import Formation

CART = Formation(name="cart1", nodes=["a", "b"], body_offsets=[[0.0, 0.0], [1.0, 0.0]])
RNS = ["rn1", "rn2", "rn3"]


def batch(node: str, seq: int, t_ns: int, formation: str = "cart1") -> bytes:
    return encode(RssBatch(t_ns=t_ns, gateway="gw", formation=formation, node=node,
                           beacon_seq=seq, rn=RNS, rss_dbm=[-60.0, -61.0, -62.0]))


def attitude(node: str, t_ns: int) -> bytes:
    return encode(AttitudeSample(t_ns=t_ns, formation="cart1", node=node, roll=0.0, pitch=0.0,
                                 yaw=0.1))


def test_a_complete_round_goes_out_once_every_node_has_attitude_at_or_after_it():
    relay = Relay([CART], "f0", dim=2)
    assert relay.rss(batch("a", 7, 1_000)) == []
    assert relay.rss(batch("b", 7, 1_000)) == []  # complete, waiting for attitude
    assert relay.attitude(attitude("a", 1_500)) == []  # b has none yet
    assert relay.attitude(attitude("b", 900)) == []  # b's is before the round
    out = relay.attitude(attitude("b", 1_000))
    assert [name for name, _ in out] == ["cart1"]
    estimate = decode(Estimate, out[0][1])  # a valid Estimate, as a fuser's
    assert (estimate.formation, estimate.t_ns, estimate.readings_used) == ("cart1", 1_000, 6)
    assert estimate.covariance_dim == 4 and len(estimate.node_position) == 2
    assert estimate.fuser == "f0"
    assert relay.attitude(attitude("a", 2_000)) == []  # released once


def test_a_round_that_lost_a_batch_is_never_published():
    relay = Relay([CART], "f0", dim=2)
    relay.attitude(attitude("a", 10_000))
    relay.attitude(attitude("b", 10_000))
    assert relay.rss(batch("a", 1, 1_000)) == []  # b's batch of round 1 lost on the way
    assert relay.rss(batch("a", 2, 2_000)) == []
    out = relay.rss(batch("b", 2, 2_000))
    assert [decode(Estimate, payload).t_ns for _, payload in out] == [2_000]


def test_other_formations_and_malformed_payloads_publish_nothing():
    relay = Relay([CART], "f0", dim=2)
    assert relay.rss(batch("a", 1, 1_000, formation="cart9")) == []
    assert relay.rss(b"\xc1 not msgpack") == []
    assert relay.attitude(b"\x93") == []
    assert relay.malformed == 2
