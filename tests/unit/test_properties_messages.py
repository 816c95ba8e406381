"""Property tests of every subscriber's decoder, `shared.messages.decode` (issue 9): whatever bytes
arrive, decoding a message type either gives a valid message of that type, which round-trips, or
raises MessageError — never another exception, which would end the subscriber's loop.

1000 examples per property (the `ci` hypothesis profile, tests/unit/conftest.py), per type.
"""

from __future__ import annotations

import copy
import itertools
import math

import msgspec
import pytest
from cofuse.shared.messages import (
    MAX_TIME_NS,
    MESSAGE_TYPES,
    AttitudeSample,
    CalibrationSamples,
    Estimate,
    GroundTruth,
    Health,
    MessageError,
    PathLossModelMsg,
    RssBatch,
    decode,
    encode,
)
from hypothesis import example, given
from hypothesis import strategies as st

T0 = 1_800_000_000_000_000_000
INT64_MIN, UINT64_MAX = -(1 << 63), (1 << 64) - 1
"""msgpack's integer range: what a hostile publisher can put on the wire."""

# What a hostile or buggy publisher puts in a field: values of every msgpack type, the
# non-finite floats, the extremes of the integer range, negative and far-future times.
HOSTILE_SCALARS = st.sampled_from([
    math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308, -1.7976931348623157e308,
    0, -1, INT64_MIN, (1 << 63) - 1, UINT64_MAX, T0 + 10 * 365 * 86400 * 10**9, "", "x",
    "\x00", b"", b"\xff", True, False, None, [], {}, [math.nan], [UINT64_MAX], {"k": math.nan},
    {"": -1}, [[math.inf]], [[]],
]).map(copy.deepcopy)  # a fresh list or dict each time: a test may mutate what it drew
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(INT64_MIN, UINT64_MAX), st.floats(),
                    st.text("ax\x00\u00e9", max_size=4), st.binary(max_size=4), HOSTILE_SCALARS)
# Nested one or two levels, which is as deep as any message goes (deeper nesting is the bytes
# test's job); flat, so that a thousand examples per type stay cheap.
VALUES = (SCALARS | st.lists(SCALARS, max_size=3) | st.lists(st.lists(SCALARS, max_size=3), max_size=2)
          | st.dictionaries(st.text("ak", max_size=2), SCALARS, max_size=2))


def field_names(message_type: type) -> list[str]:
    return [f.name for f in msgspec.structs.fields(message_type)]


# Valid messages of each type: what an honest publisher sends.
# Any string is a valid name on the wire (the site file restricts names, not the decoder).
NAMES = st.sampled_from(["rn01", "mn1a", "cart1", "", "\u00fc/#*", "x" * 100])
TIMES = st.integers(0, MAX_TIME_NS)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
RSS = st.floats(-120.0, -1e-9)
ANGLES = st.floats(-10.0, 10.0)


@st.composite
def rss_batches(draw) -> RssBatch:
    n, m = draw(st.integers(0, 3)), draw(st.integers(0, 2))
    return RssBatch(t_ns=draw(TIMES), gateway=draw(NAMES), formation=draw(NAMES),
                    node=draw(NAMES), beacon_seq=draw(st.none() | st.integers(0, UINT64_MAX)),
                    rn=draw(st.lists(NAMES, min_size=n, max_size=n)),
                    rss_dbm=draw(st.lists(RSS, min_size=n, max_size=n)),
                    rss_t_ns=draw(st.just([]) | st.lists(TIMES, min_size=n, max_size=n)),
                    peer=draw(st.lists(NAMES, min_size=m, max_size=m)),
                    peer_rss_dbm=draw(st.lists(RSS, min_size=m, max_size=m)))


@st.composite
def calibration_samples(draw) -> CalibrationSamples:
    n = draw(st.integers(0, 3))
    return CalibrationSamples(t_ns=draw(TIMES), gateway=draw(NAMES),
                              beacon_seq=draw(st.integers(0, UINT64_MAX)),
                              tx=draw(st.lists(NAMES, min_size=n, max_size=n)),
                              rx=draw(st.lists(NAMES, min_size=n, max_size=n)),
                              distance_m=draw(st.lists(st.floats(1e-3, 1e3), min_size=n,
                                                       max_size=n)),
                              rss_dbm=draw(st.lists(RSS, min_size=n, max_size=n)))


@st.composite
def models(draw) -> PathLossModelMsg:
    offsets = st.dictionaries(NAMES, st.floats(-40.0, 40.0), max_size=2)
    return PathLossModelMsg(t_ns=draw(TIMES), kind=draw(st.sampled_from(["log", "ieee"])),
                            A=draw(FINITE), n=draw(st.floats(1e-3, 10.0)),
                            sigma=draw(st.floats(0.1, 30.0)), d0=draw(st.floats(1e-3, 10.0)),
                            max_range=draw(st.none() | st.floats(1e-3, 1e3)),
                            rx_offsets=draw(offsets), tx_offsets=draw(offsets),
                            n_samples=draw(st.integers(0, UINT64_MAX)),
                            residual_sigma=draw(FINITE), fitted_at_ns=draw(TIMES),
                            valid_from_ns=draw(st.none() | TIMES))


@st.composite
def placed(draw) -> dict:
    """The fields of a formation's state shared by Estimate and GroundTruth, in 2D or 3D."""
    dim, nodes = draw(st.sampled_from([2, 3])), draw(st.integers(0, 2))
    vector = st.lists(FINITE, min_size=dim, max_size=dim)
    return {"t_ns": draw(TIMES), "formation": draw(NAMES), "position": draw(vector),
            "velocity": draw(vector), "node": draw(st.lists(NAMES, min_size=nodes, max_size=nodes)),
            "node_position": draw(st.lists(vector, min_size=nodes, max_size=nodes))}


@st.composite
def estimates(draw) -> Estimate:
    fields = draw(placed())
    dim = len(fields["position"])
    # A few values repeated: a full matrix of draws would cost more than its decoding, and any
    # finite values are valid.
    covariance = list(itertools.islice(itertools.cycle(draw(
        st.lists(FINITE, min_size=1, max_size=3))), 4 * dim * dim))
    return Estimate(**fields, covariance=covariance, covariance_dim=2 * dim,
                    readings_used=draw(st.integers(0, 1000)),
                    readings_rejected=draw(st.integers(0, 1000)),
                    attitude_age_ns=draw(st.integers(-1, UINT64_MAX)),
                    attitude_stale=draw(st.booleans()),
                    track_start=draw(st.sampled_from(["", "first", "silence", "resumed"])),
                    fuser=draw(NAMES))


@st.composite
def truths(draw) -> GroundTruth:
    return GroundTruth(**draw(placed()), roll=draw(ANGLES), pitch=draw(ANGLES), yaw=draw(ANGLES))


VALID = {
    RssBatch: rss_batches(),
    AttitudeSample: st.builds(AttitudeSample, t_ns=TIMES, formation=NAMES, node=NAMES,
                              roll=ANGLES, pitch=ANGLES, yaw=ANGLES),
    CalibrationSamples: calibration_samples(),
    PathLossModelMsg: models(),
    Estimate: estimates(),
    GroundTruth: truths(),
    Health: st.builds(Health, t_ns=TIMES, service=NAMES, instance=NAMES, started_ns=TIMES,
                      counters=st.dictionaries(NAMES, st.integers(0, UINT64_MAX), max_size=3)),
}


def test_every_message_type_has_a_strategy():
    assert set(VALID) == set(MESSAGE_TYPES)


def decodes_or_refuses(message_type: type, payload: bytes) -> None:
    """The claim: MessageError, or a valid message that survives another round trip."""
    try:
        message = decode(message_type, payload)
    except MessageError:
        return
    assert isinstance(message, message_type)
    assert decode(message_type, encode(message)) == message


BY_TYPE = pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda t: t.__name__)
ALL_FIELDS = sorted({name for t in MESSAGE_TYPES for name in field_names(t)})


@given(payload=st.binary(max_size=64))
# Nesting deeper than the decoder's recursion limit, in a field the type does not have (skipped
# unread) or in one it has: msgspec raised RecursionError, which no subscriber caught, so a
# 1 kB payload ended the fuser, calibrate, the recorder and viz.
@example(payload=b"\x81\xa4junk" + b"\x91" * 2000 + b"\xc0")
@example(payload=b"\x81\xa4t_ns" + b"\x81\xa1k" * 2000 + b"\xc0")
# A time beyond int64 (msgpack's uint64) was accepted, and overflowed numpy in the fuser's
# assembler (OverflowError) when it ran without the clock check (--no-clock-check).
@example(payload=msgspec.msgpack.encode({"t_ns": 1 << 63, "gateway": "g", "formation": "f",
                                         "node": "n", "rn": ["r"], "rss_dbm": [-50.0]}))
def test_arbitrary_bytes_decode_or_raise_message_error(payload):
    for message_type in MESSAGE_TYPES:
        decodes_or_refuses(message_type, payload)


@given(fields=st.fixed_dictionaries({}, optional=dict.fromkeys(ALL_FIELDS, VALUES)),
       extra=st.dictionaries(st.text("schema_", max_size=7), VALUES, max_size=2))
def test_arbitrary_msgpack_maps_decode_or_raise_message_error(fields, extra):
    # Any subset of the messages' fields, each with any value, and keys no message has; every
    # type's decoder reads the same map.
    payload = msgspec.msgpack.encode(fields | extra)
    for message_type in MESSAGE_TYPES:
        decodes_or_refuses(message_type, payload)


# Up to three edits of a valid message's fields (index, edit, value, element index; indices are
# taken modulo the lengths), then damage to its bytes (cut at, flip at, flip mask): as few draws
# as possible, since each costs more than the decoding under test.
EDITS = st.lists(st.tuples(st.integers(0, 63), st.sampled_from(["set", "drop", "element"]),
                           SCALARS | st.lists(SCALARS, max_size=2), st.integers(0, 63)),
                 min_size=1, max_size=3)
DAMAGE = st.tuples(st.integers(0, 1 << 12), st.integers(0, 1 << 12), st.integers(1, 255))


@BY_TYPE
@given(data=st.data())
def test_valid_messages_round_trip_and_mutated_ones_decode_or_raise(message_type, data):
    message = data.draw(VALID[message_type])
    payload = encode(message)
    assert decode(message_type, payload) == message
    assert decode(message_type, bytearray(payload)) == message
    fields = msgspec.to_builtins(message)
    names = field_names(message_type)
    for index, edit, value, element in data.draw(EDITS):
        name = names[index % len(names)]
        column = fields.get(name)
        if edit == "element" and isinstance(column, list) and column:
            # One element of a column or vector: a NaN reading, a string among numbers...
            column[element % len(column)] = value
        elif edit == "drop":
            fields.pop(name, None)
        else:
            fields[name] = value
    decodes_or_refuses(message_type, msgspec.msgpack.encode(fields))
    # A truncated or bit-flipped payload, as a lossy link would deliver it.
    cut, at, mask = data.draw(DAMAGE)
    decodes_or_refuses(message_type, payload[:cut % (len(payload) + 1)])
    flipped = bytearray(payload)
    flipped[at % len(payload)] ^= mask
    decodes_or_refuses(message_type, bytes(flipped))
