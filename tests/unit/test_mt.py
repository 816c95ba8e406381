"""MT framing and AF_INCOMING_MSG / cofuse payload codec (SPEC §3)."""

import random

import pytest
from cofuse.shared import mt


def af(data: bytes, src=0x0211, cluster=mt.CLUSTER_MN_RSS, extended=False) -> mt.AfIncomingMsg:
    return mt.AfIncomingMsg(group_id=0, cluster_id=cluster, src_addr=src, src_endpoint=0x0A,
                            dst_endpoint=0x0A, was_broadcast=0, link_quality=200, security_use=0,
                            timestamp=123456, trans_seq=9, data=data,
                            mac_src_addr=src if extended else None, radius=30 if extended else None)


def frame(seq: int, extended=False) -> bytes:
    payload = mt.encode_rss_payload(seq, [(0x0101, -50), (0x0102, -61)])
    return mt.af_incoming_frame(af(payload, extended=extended))


def test_encode_frame_layout():
    raw = mt.encode_frame(0x44, 0x81, b"\x01\x02")
    assert raw == bytes([0xFE, 2, 0x44, 0x81, 1, 2, 2 ^ 0x44 ^ 0x81 ^ 1 ^ 2])


def test_frames_split_across_reads_at_every_byte():
    stream = frame(1) + frame(2) + frame(3)
    for cut in range(1, len(stream)):
        framer = mt.MtFramer()
        frames = framer.feed(stream[:cut]) + framer.feed(stream[cut:])
        assert [mt.decode_rss_payload(mt.decode_af_incoming_msg(f.data).data).beacon_seq
                for f in frames] == [1, 2, 3]
    framer = mt.MtFramer()
    frames = [f for byte in stream for f in framer.feed(bytes([byte]))]
    assert len(frames) == 3 and framer.pending == 0


def test_garbage_between_frames_is_skipped_and_counted():
    framer = mt.MtFramer()
    frames = framer.feed(b"\x00\x11garbage" + frame(1) + b"\x01\x02\x03" + frame(2))
    assert len(frames) == 2
    assert framer.counters.garbage_bytes == 9 + 3


def test_bad_fcs_is_dropped_and_the_next_frame_found():
    bad = bytearray(frame(1))
    bad[-1] ^= 0x55
    framer = mt.MtFramer()
    frames = framer.feed(bytes(bad) + frame(2))
    assert len(frames) == 1 and framer.counters.bad_fcs == 1 and framer.counters.truncated == 0
    assert mt.decode_rss_payload(mt.decode_af_incoming_msg(frames[0].data).data).beacon_seq == 2


def test_truncated_frame_followed_by_a_frame():
    framer = mt.MtFramer()
    frames = framer.feed(frame(1)[:12] + frame(2))
    assert len(frames) == 1 and framer.counters.truncated == 1 and framer.counters.bad_fcs == 0


def test_truncated_frame_waits_when_the_following_frame_is_split():
    framer = mt.MtFramer()
    stream = frame(1)[:12] + frame(2)
    assert framer.feed(stream[:20]) == []
    assert len(framer.feed(stream[20:])) == 1
    assert framer.counters.truncated == 1


def test_truncated_frame_at_end_of_stream_is_counted_on_flush():
    framer = mt.MtFramer()
    assert framer.feed(frame(1) + frame(2)[:10]) != []
    assert framer.pending == 10
    assert framer.flush() == []
    assert framer.counters.truncated == 1 and framer.pending == 0


def test_flush_recovers_a_short_frame_inside_a_long_truncated_one():
    long_frame = mt.encode_frame(0x44, 0x81, bytes(range(1, 200)))
    short = mt.encode_frame(0x45, 0x80, b"\x00")
    framer = mt.MtFramer()
    assert framer.feed(long_frame[:20] + short) == []
    assert framer.flush() == [mt.MtFrame(0x45, 0x80, b"\x00")]
    assert framer.counters.truncated == 1


def test_oversized_len_is_rejected():
    framer = mt.MtFramer()
    frames = framer.feed(b"\xfe\xff\x44\x81" + frame(5))
    assert len(frames) == 1 and framer.counters.oversize == 1


def test_buffer_stays_bounded_on_noise():
    rng = random.Random(1)
    framer = mt.MtFramer()
    worst = 0
    for _ in range(200):
        framer.feed(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 2000))))
        worst = max(worst, framer.pending)
    assert worst < 3 * mt.MAX_FRAME_LEN
    assert len(framer.feed(b"\x00" * 300 + frame(1))) >= 1


def test_encode_frame_refuses_oversized_data():
    with pytest.raises(mt.MtError):
        mt.encode_frame(0x44, 0x81, bytes(251))


@pytest.mark.parametrize("extended", [False, True])
def test_af_incoming_msg_both_layouts(extended):
    payload = mt.encode_rss_payload(77, [(0x0101, -50)])
    message = af(payload, extended=extended)
    data = mt.encode_af_incoming_msg(message)
    assert len(data) == (20 if extended else 17) + len(payload)
    assert mt.decode_af_incoming_msg(data) == message


@pytest.mark.parametrize("data", [b"\x00" * 10, mt.encode_af_incoming_msg(af(b"abc")) + b"\x00"])
def test_af_incoming_msg_bad_lengths(data):
    with pytest.raises(mt.MtError):
        mt.decode_af_incoming_msg(data)


def test_rss_payload_round_trip_and_range_filter():
    data = mt.encode_rss_payload(65535, [(0x0101, -50), (0x0102, 0), (0x0103, -121),
                                         (0x0104, -120), (0x0105, -1), (0x0106, 5)])
    payload = mt.decode_rss_payload(data)
    assert payload.beacon_seq == 65535 and payload.version == 1
    assert payload.readings == [(0x0101, -50), (0x0104, -120), (0x0105, -1)]
    assert payload.out_of_range == 3


@pytest.mark.parametrize("data", [b"\x01\x00", b"\x02\x01\x00\x00",
                                  mt.encode_rss_payload(1, [(1, -50)])[:-1],
                                  mt.encode_rss_payload(1, [(1, -50)]) + b"\x00"])
def test_rss_payload_malformed(data):
    with pytest.raises(mt.MtError):
        mt.decode_rss_payload(data)
