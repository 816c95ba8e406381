"""Property tests of the serial side of `cofuse ingest` (issue 9): the MT framer (shared/mt.py) on
any byte stream, and the frames it finds through the payload decoders and FrameTranslator
(services/ingest/translate.py), as services/ingest/cli.py chains them.

The framing guarantee tested, precisely. The framer tries a frame at every SOF byte (0xFE) it
meets and accepts it when its XOR check passes; after a bad frame it moves on by one byte. So:

- after garbage without a SOF byte, the next valid frame is found, whatever the garbage;
- after garbage or a corrupted frame that has SOF bytes, a valid frame is lost only when one of
  those SOF bytes starts a false frame (at most 255 bytes long) that passes the 8-bit XOR check
  by chance (1 in 256 per false SOF) and reaches past the valid frame's first byte. Every other
  valid frame is decoded, in order, however the bytes are split into reads.

1000 examples per property (the `ci` hypothesis profile, tests/unit/conftest.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from cofuse.services.ingest.translate import FrameTranslator
from cofuse.shared import mt
from cofuse.shared.messages import CalibrationSamples, RssBatch, decode, encode
from cofuse.shared.service import Counters
from cofuse.shared.site import load_site
from hypothesis import example, given
from hypothesis import strategies as st

SITE = load_site(Path(__file__).resolve().parents[2] / "configs" / "site.toml")
RN_ADDRESSES = sorted(SITE.rn_by_address)
MN_ADDRESSES = sorted(SITE.mn_by_address)


class Valid(NamedTuple):
    frame: mt.MtFrame


class Noise(NamedTuple):
    data: bytes


def frame_bytes(frame: mt.MtFrame) -> bytes:
    return mt.encode_frame(frame.cmd0, frame.cmd1, frame.data)


BYTE = st.integers(0, 255)
FRAMES = st.builds(mt.MtFrame, BYTE, BYTE, st.binary(max_size=mt.MAX_DATA_LEN))


@st.composite
def corrupted(draw, frames=FRAMES) -> Noise:
    """A valid frame as a noisy line delivers it: a byte changed, cut short, or a byte lost or
    inserted (the FCS no longer fits, or LEN now claims a different length)."""
    data = bytearray(frame_bytes(draw(frames)))
    kind = draw(st.sampled_from(["flip", "cut", "lose", "insert"]))
    at = draw(st.integers(0, len(data) - 1))
    if kind == "flip":
        data[at] ^= draw(st.integers(1, 255))
    elif kind == "cut":
        del data[at:]
    elif kind == "lose":
        del data[at]
    else:
        data.insert(at, draw(BYTE))
    return Noise(bytes(data))


def noise(frames=FRAMES) -> st.SearchStrategy[Noise]:
    return st.one_of(
        st.binary(max_size=40).map(Noise),
        # False SOFs: a LEN above 250, a LEN that runs past the end of the stream.
        st.tuples(st.sampled_from([b"\xfe", b"\xfe\xfe"]), st.binary(max_size=6)).map(
            lambda parts: Noise(b"".join(parts))),
        corrupted(frames))


def assemble(segments) -> tuple[bytes, list[tuple[int, mt.MtFrame]]]:
    """The byte stream of `segments` and each valid frame with its offset in it."""
    stream, valid = bytearray(), []
    for segment in segments:
        if isinstance(segment, Valid):
            valid.append((len(stream), segment.frame))
            stream += frame_bytes(segment.frame)
        else:
            stream += segment.data
    return bytes(stream), valid


def covered(stream: bytes, start: int) -> bool:
    """Whether a false frame that passes the XOR check, starting at a SOF byte before `start`,
    reaches past `start` (then the framer may take it and lose the frame at `start`)."""
    for q in range(max(0, start - mt.MAX_FRAME_LEN), start):
        if stream[q] != mt.SOF or q + 1 >= len(stream):
            continue
        length = stream[q + 1]
        end = q + length + mt.FRAME_OVERHEAD
        if (length <= mt.MAX_DATA_LEN and start < end <= len(stream)
                and mt.fcs(stream[q + 1:end - 1]) == stream[end - 1]):
            return True
    return False


def is_subsequence(needed: list, found: list) -> bool:
    remaining = iter(found)
    return all(any(item == candidate for candidate in remaining) for item in needed)


def read_in_chunks(framer: mt.MtFramer, stream: bytes, cuts: list[int]) -> list[mt.MtFrame]:
    """Feed `stream` split at `cuts` (as a serial port returns it), then flush; the frames.
    The buffer stays bounded after every read."""
    frames, at = [], 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts) + [len(stream)]:
        frames += framer.feed(stream[at:cut])
        at = cut
        assert framer.pending < 3 * mt.MAX_FRAME_LEN
    frames += framer.flush()
    assert framer.pending == 0
    return frames


SEGMENTS = st.lists(FRAMES.map(Valid) | noise(), max_size=10)
CUTS = st.lists(st.integers(0, 1 << 12), max_size=6)


@given(segments=SEGMENTS, cuts=CUTS)
# A frame cut short inside a frame: the next valid frame is found after it.
@example(segments=[Noise(b"\xfe\x05\x01\x02"), Valid(mt.MtFrame(0x44, 0x81, b"\xfe" * 3))],
         cuts=[3])
def test_the_framer_finds_every_valid_frame_no_chance_frame_covers(segments, cuts):
    stream, valid = assemble(segments)
    framer = mt.MtFramer()
    frames = read_in_chunks(framer, stream, cuts)
    # How the bytes arrived in reads changes nothing.
    whole = mt.MtFramer()
    assert frames == whole.feed(stream) + whole.flush()
    assert framer.counters == whole.counters
    needed = [frame for start, frame in valid if not covered(stream, start)]
    assert is_subsequence(needed, frames)
    # Every byte is accounted for: in a frame, skipped as garbage, or the SOF of a bad frame.
    c = framer.counters
    assert c.frames == len(frames)
    assert (sum(len(f.data) + mt.FRAME_OVERHEAD for f in frames) + c.garbage_bytes + c.bad_fcs
            + c.truncated + c.oversize) == len(stream)


NO_SOF = st.binary(max_size=40).map(lambda data: Noise(data.replace(b"\xfe", b"")))


@given(segments=st.lists(FRAMES.map(Valid) | NO_SOF, max_size=10), cuts=CUTS)
def test_after_garbage_without_a_sof_byte_the_next_frame_is_found(segments, cuts):
    stream, valid = assemble(segments)
    framer = mt.MtFramer()
    assert read_in_chunks(framer, stream, cuts) == [frame for _, frame in valid]
    assert framer.counters.garbage_bytes == sum(len(s.data) for s in segments
                                                if isinstance(s, Noise))


# Frames as a coordinator sends them: AF_INCOMING_MSG with cofuse's payload, mostly from the
# site's nodes with readings in range, else from any address, of any cluster, any int8 RSS.
KNOWN_RN, KNOWN_MN = st.sampled_from(RN_ADDRESSES), st.sampled_from(MN_ADDRESSES)
ADDRESSES = KNOWN_RN | KNOWN_MN | st.integers(0, 0xFFFF)
RSS = st.one_of(st.integers(-120, -1), st.integers(-120, -1), st.integers(-128, 127))
READINGS = st.lists(st.tuples(KNOWN_RN | ADDRESSES, RSS), max_size=12)


@st.composite
def coordinator_frames(draw) -> mt.MtFrame:
    if draw(st.booleans()):  # an MN's report, as the coordinator relays most frames
        cluster, sender = mt.CLUSTER_MN_RSS, KNOWN_MN
    else:
        cluster = draw(st.sampled_from([mt.CLUSTER_RN_RSS, 0x0000, 0x0402, 0xFC03, 0xFFFF]))
        sender = KNOWN_RN | ADDRESSES if cluster == mt.CLUSTER_RN_RSS else ADDRESSES
    payload = mt.encode_rss_payload(draw(st.integers(0, 0xFFFF)), draw(READINGS))
    trailer = draw(st.sampled_from([(None, None), (0x1234, 7)]))
    message = mt.AfIncomingMsg(0, cluster, draw(sender), 10, 10, 0, 200, 0,
                               draw(st.integers(0, 0xFFFFFFFF)), draw(BYTE), payload, *trailer)
    return mt.MtFrame(mt.CMD0_AF_AREQ, mt.CMD1_AF_INCOMING_MSG, mt.encode_af_incoming_msg(message))


@st.composite
def af_frames_of_any_data(draw) -> mt.MtFrame:
    """AF_INCOMING_MSG with any body, or with a valid header whose payload is any bytes."""
    if draw(st.booleans()):
        return mt.MtFrame(mt.CMD0_AF_AREQ, mt.CMD1_AF_INCOMING_MSG, draw(st.binary(max_size=40)))
    message = mt.AfIncomingMsg(0, draw(st.sampled_from([mt.CLUSTER_MN_RSS, mt.CLUSTER_RN_RSS])),
                               draw(ADDRESSES), 10, 10, 0, 200, 0, 0, 0,
                               draw(st.binary(max_size=30)))
    return mt.MtFrame(mt.CMD0_AF_AREQ, mt.CMD1_AF_INCOMING_MSG, mt.encode_af_incoming_msg(message))


INGEST_FRAMES = st.one_of(coordinator_frames(), coordinator_frames(), af_frames_of_any_data(),
                          FRAMES)


def translated(translator: FrameTranslator, frame: mt.MtFrame):
    """What the translator makes of one frame: None (counted) or a valid wire message."""
    message = translator.translate(frame, 7)
    if message is not None:
        assert isinstance(message, RssBatch | CalibrationSamples)
        assert decode(type(message), encode(message)) == message
    return message


@given(frame=coordinator_frames())
def test_a_coordinator_frame_of_known_nodes_becomes_their_readings(frame):
    translator = FrameTranslator(SITE, "gw0", Counters())
    message = translated(translator, frame)
    af = mt.decode_af_incoming_msg(frame.data)
    payload = mt.decode_rss_payload(af.data)
    anchors = [(SITE.rn_by_address[a].name, float(rss)) for a, rss in payload.readings
               if a in SITE.rn_by_address]
    if af.cluster_id == mt.CLUSTER_MN_RSS and af.src_addr in SITE.mn_by_address and anchors:
        assert isinstance(message, RssBatch)
        assert message.node == SITE.mn_by_address[af.src_addr].name
        assert message.beacon_seq == payload.beacon_seq
        assert list(zip(message.rn, message.rss_dbm)) == anchors
    elif message is None:
        assert sum(translator.counters.snapshot().values()) >= 1  # dropped, and counted


@given(segments=st.lists(INGEST_FRAMES.map(Valid) | noise(INGEST_FRAMES), max_size=8),
       cuts=CUTS)
def test_ingest_turns_every_uncovered_frame_into_its_message_whatever_surrounds_it(segments,
                                                                                   cuts):
    stream, valid = assemble(segments)
    framer = mt.MtFramer()
    translator = FrameTranslator(SITE, "gw0", Counters())
    messages = [translated(translator, frame) for frame in read_in_chunks(framer, stream, cuts)]
    alone = FrameTranslator(SITE, "gw0", Counters())
    needed = [translated(alone, frame) for start, frame in valid if not covered(stream, start)]
    assert is_subsequence([m for m in needed if m is not None],
                          [m for m in messages if m is not None])
