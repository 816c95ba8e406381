"""Wire messages: every type round-trips; malformed payloads raise MessageError."""

import math

import msgspec
import pytest
from cofuse.shared import messages as m


def examples() -> list[m._Message]:
    return [
        m.RssBatch(t_ns=1_700_000_000_000_000_000, gateway="gw0", formation="cart1", node="mn1a",
                   beacon_seq=7, rn=["rn01", "rn02"], rss_dbm=[-51.0, -63.0],
                   peer=["mn1b"], peer_rss_dbm=[-30.0]),
        m.AttitudeSample(t_ns=5, formation="cart1", node="mn1a", roll=0.01, pitch=-0.02, yaw=1.5),
        m.CalibrationSamples(t_ns=5, gateway="gw0", beacon_seq=1, tx=["rn01"], rx=["rn02"],
                             distance_m=[5.0], rss_dbm=[-52.0]),
        m.PathLossModelMsg(t_ns=5, kind="log", A=-37.342, n=1.9236, sigma=3.013,
                           rx_offsets={"rn01": 0.5}, tx_offsets={"mn1a": -0.5}, n_samples=400,
                           residual_sigma=2.9, fitted_at_ns=4, max_range=8.1),
        m.Estimate(t_ns=5, formation="cart1", position=[1.0, 3.0], velocity=[0.5, 0.0],
                   covariance=[float(i == j) for i in range(4) for j in range(4)],
                   covariance_dim=4, node=["mn1a", "mn1b"],
                   node_position=[[1.0, 3.0], [1.0, 2.5]], readings_used=18,
                   readings_rejected=2, attitude_age_ns=20_000_000),
        m.GroundTruth(t_ns=5, formation="cart1", position=[1.0, 2.0, 3.0],
                      velocity=[0.0, 0.5, 0.0], node=["mn1a"], node_position=[[1.0, 2.0, 3.0]],
                      roll=0.0, pitch=0.0, yaw=0.0),
        m.Health(t_ns=5, service="ingest", instance="gw0", started_ns=1,
                 counters={"frames": 10, "bad_fcs": 1}),
    ]


@pytest.mark.parametrize("message", examples(), ids=lambda msg: type(msg).__name__)
def test_round_trip_as_msgpack_map(message):
    payload = m.encode(message)
    assert m.decode(type(message), payload) == message
    as_map = msgspec.msgpack.decode(payload)  # what a consumer in another language sees
    assert isinstance(as_map, dict)
    assert as_map["schema"] == message.schema and as_map["t_ns"] == message.t_ns


def test_every_message_type_has_an_example():
    assert {type(x) for x in examples()} == set(m.MESSAGE_TYPES)


def test_unknown_fields_are_ignored():
    raw = msgspec.structs.asdict(examples()[1]) | {"added_in_schema_2": [1, 2]}
    assert m.decode(m.AttitudeSample, msgspec.msgpack.encode(raw)) == examples()[1]


def test_zbytes_like_payload_is_accepted():
    class FakeZBytes:
        def to_bytes(self):
            return m.encode(examples()[1])
    assert m.decode(m.AttitudeSample, FakeZBytes()) == examples()[1]


def _raw(message, **changes):
    return msgspec.msgpack.encode(msgspec.structs.asdict(message) | changes)


@pytest.mark.parametrize("changes, fragment", [
    ({"rss_dbm": [-51.0, math.nan]}, "rss_dbm[1]"),
    ({"rss_dbm": [-51.0, math.inf]}, "rss_dbm[1]"),
    ({"rss_dbm": [-51.0]}, "columns differ"),
    ({"peer_rss_dbm": []}, "columns differ"),
    ({"rss_dbm": ["loud", -50.0]}, "Expected `float`"),
    ({"beacon_seq": -1}, "beacon_seq"),
    ({"t_ns": -5}, "t_ns"),
])
def test_malformed_rss_batch_is_rejected(changes, fragment):
    with pytest.raises(m.MessageError, match="malformed RssBatch") as info:
        m.decode(m.RssBatch, _raw(examples()[0], **changes))
    assert fragment in str(info.value)


def test_missing_field_is_rejected():
    raw = msgspec.structs.asdict(examples()[1])
    del raw["yaw"]
    with pytest.raises(m.MessageError, match="yaw"):
        m.decode(m.AttitudeSample, msgspec.msgpack.encode(raw))


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02\x03", b"not msgpack at all"])
def test_garbage_bytes_are_rejected(payload):
    with pytest.raises(m.MessageError):
        m.decode(m.Estimate, payload)


@pytest.mark.parametrize("changes, fragment", [
    ({"covariance": [0.0] * 15}, "covariance"),
    ({"covariance_dim": 6}, "covariance_dim"),
    ({"velocity": [0.0]}, "velocity"),
    ({"node_position": [[1.0, 3.0], [1.0]]}, "node_position[1]"),
    ({"node_position": [[1.0, 3.0]]}, "columns differ"),
    ({"position": [1.0]}, "2 or 3"),
    ({"covariance": [math.nan] + [0.0] * 15}, "covariance[0]"),
])
def test_malformed_estimate_is_rejected(changes, fragment):
    with pytest.raises(m.MessageError) as info:
        m.decode(m.Estimate, _raw(examples()[4], **changes))
    assert fragment in str(info.value)


def test_invalid_message_cannot_be_constructed_either():
    with pytest.raises(m.MessageError, match="roll"):
        m.AttitudeSample(t_ns=1, formation="f", node="n", roll=math.nan, pitch=0.0, yaw=0.0)


def test_calibration_distance_must_be_positive():
    with pytest.raises(m.MessageError, match="distance_m"):
        m.decode(m.CalibrationSamples, _raw(examples()[2], distance_m=[0.0]))


@pytest.mark.parametrize("changes, fragment", [
    ({"sigma": 1e-200}, "sigma"),
    ({"sigma": 0.05}, "sigma"),
    ({"sigma": 31.0}, "sigma"),
    ({"n": 0.0}, "`n`"),
    ({"n": -2.0}, "`n`"),
    ({"n": 10.5}, "`n`"),
    ({"d0": 0.0}, "d0"),
    ({"max_range": 0.0}, "max_range"),
    ({"max_range": math.inf}, "max_range"),
    ({"rx_offsets": {"rn01": 41.0}}, "rx_offsets['rn01']"),
    ({"tx_offsets": {"mn1a": -40.5}}, "tx_offsets['mn1a']"),
    ({"tx_offsets": {"mn1a": math.nan}}, "tx_offsets['mn1a']"),
])
def test_an_unphysical_model_is_rejected(changes, fragment):
    with pytest.raises(m.MessageError, match="malformed PathLossModelMsg") as info:
        m.decode(m.PathLossModelMsg, _raw(examples()[3], **changes))
    assert fragment in str(info.value)


def test_model_bounds_are_inclusive():
    edge = msgspec.structs.replace(examples()[3], n=10.0, sigma=0.1, rx_offsets={"rn01": 40.0})
    assert m.decode(m.PathLossModelMsg, m.encode(edge)) == edge
    widest = msgspec.structs.replace(edge, sigma=30.0, n=1e-3)
    assert m.decode(m.PathLossModelMsg, m.encode(widest)) == widest


@pytest.mark.parametrize("message", examples(), ids=lambda msg: type(msg).__name__)
def test_a_future_schema_is_rejected_and_the_current_one_accepted(message):
    with pytest.raises(m.MessageError, match="schema"):
        m.decode(type(message), _raw(message, schema=message.schema + 1))
    assert m.decode(type(message), _raw(message, schema=message.schema)) == message


def test_model_kind_is_checked():
    with pytest.raises(m.MessageError, match="kind"):
        m.decode(m.PathLossModelMsg, _raw(examples()[3], kind="cubic"))


def test_decode_of_a_non_message_type_is_a_type_error():
    with pytest.raises(TypeError):
        m.decode(dict, b"\x80")
