"""TI Z-Stack Monitor-and-Test (MT) serial framing and the messages cofuse reads from it (SPEC §3).

Framing is kept apart from any port (pyserial's advice): `MtFramer.feed(bytes)` returns the
complete, FCS-checked frames found so far and keeps back only the bytes of an unfinished frame
(fewer than three frames' worth), so its buffer is bounded whatever arrives. Frame layout:

    SOF 0xFE | LEN | CMD0 | CMD1 | DATA[LEN] | FCS      FCS = XOR of LEN .. last DATA byte

After any bad frame the framer resynchronises on the next 0xFE *after that frame's SOF*, so a
frame following a truncated one is still found. Counters say what was discarded:

- `bad_fcs`     — a complete frame whose FCS did not match (line noise);
- `truncated`   — a frame cut short: another valid frame starts inside it, or no more bytes came
                  for it (`flush`, called by the reader when the line goes idle or the port closes);
- `oversize`    — a LEN above 250, which no MT frame has (a false SOF, or noise);
- `garbage_bytes` — bytes skipped while hunting for a SOF.

On top of the framing: AF_INCOMING_MSG (CMD0 0x44, CMD1 0x81) in its two layouts (17 + Len and,
on newer stacks, 20 + Len bytes), and cofuse's application payload for ClusterIds 0xFC01 (an MN
relays the RSS of its beacon as recorded by the RNs and its buddies) and 0xFC02 (an RN reports
the RSS it heard from other RNs): `u8 version=1, u16 beacon_seq, u8 count, count × (u16 addr,
i8 rssi_dbm)`, little-endian.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import NamedTuple

SOF = 0xFE
MAX_DATA_LEN = 250
FRAME_OVERHEAD = 5  # SOF, LEN, CMD0, CMD1, FCS
MAX_FRAME_LEN = MAX_DATA_LEN + FRAME_OVERHEAD

TYPE_AREQ = 0x40
SUBSYSTEM_AF = 0x04
CMD0_AF_AREQ = TYPE_AREQ | SUBSYSTEM_AF  # 0x44
CMD1_AF_INCOMING_MSG = 0x81

CLUSTER_MN_RSS = 0xFC01
CLUSTER_RN_RSS = 0xFC02
PAYLOAD_VERSION = 1

# RSS at or above 0 dBm, or below -120 dBm, is not a reading (SPEC §3): a radio reports such
# values only for an empty or corrupt measurement slot.
RSS_MAX_EXCLUSIVE = 0
RSS_MIN = -120


class MtError(ValueError):
    """An MT frame body or cofuse payload that does not have the expected layout."""


class MtFrame(NamedTuple):
    cmd0: int
    cmd1: int
    data: bytes

    @property
    def is_af_incoming_msg(self) -> bool:
        return self.cmd0 == CMD0_AF_AREQ and self.cmd1 == CMD1_AF_INCOMING_MSG


def fcs(body: bytes | bytearray | memoryview) -> int:
    """XOR of all bytes of `body` (LEN through the last data byte)."""
    value = 0
    for byte in body:
        value ^= byte
    return value


def encode_frame(cmd0: int, cmd1: int, data: bytes) -> bytes:
    """One MT frame with SOF, LEN and FCS."""
    if len(data) > MAX_DATA_LEN:
        raise MtError(f"MT data is {len(data)} bytes; at most {MAX_DATA_LEN} fit in a frame")
    body = bytes((len(data), cmd0, cmd1)) + data
    return bytes((SOF,)) + body + bytes((fcs(body),))


@dataclass
class FramerCounters:
    frames: int = 0
    bad_fcs: int = 0
    truncated: int = 0
    oversize: int = 0
    garbage_bytes: int = 0


@dataclass
class MtFramer:
    """Incremental MT frame parser with a bounded buffer (fewer than 3 × 255 bytes)."""

    counters: FramerCounters = field(default_factory=FramerCounters)
    _buffer: bytearray = field(default_factory=bytearray, repr=False)

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buffer)

    def feed(self, data: bytes | bytearray | memoryview) -> list[MtFrame]:
        """The complete frames that `data` finishes; keeps any partial frame for the next call."""
        frames: list[MtFrame] = []
        view = memoryview(data)
        # Appending in frame-sized slices and parsing after each keeps the buffer bounded even
        # when one read returns megabytes.
        for start in range(0, len(view), MAX_FRAME_LEN):
            self._buffer += view[start:start + MAX_FRAME_LEN]
            self._parse(frames, final=False)
        return frames

    def flush(self) -> list[MtFrame]:
        """Give up on any partial frame (the line went idle or the port closed): it is counted as
        truncated, and frames found after its SOF are returned."""
        frames: list[MtFrame] = []
        self._parse(frames, final=True)
        return frames

    def _parse(self, frames: list[MtFrame], *, final: bool) -> None:
        buf, counters = self._buffer, self.counters
        while buf:
            sof = buf.find(SOF)
            if sof < 0:
                counters.garbage_bytes += len(buf)
                buf.clear()
                return
            if sof > 0:
                counters.garbage_bytes += sof
                del buf[:sof]
            if len(buf) < 2:
                if final:
                    counters.truncated += 1
                    buf.clear()
                return
            length = buf[1]
            if length > MAX_DATA_LEN:
                counters.oversize += 1
                del buf[:1]
                continue
            total = length + FRAME_OVERHEAD
            if len(buf) < total:
                if not final:
                    return
                counters.truncated += 1
                del buf[:1]
                continue
            if buf[total - 1] == fcs(buf[1:total - 1]):
                frames.append(MtFrame(buf[2], buf[3], bytes(buf[4:total - 1])))
                counters.frames += 1
                del buf[:total]
                continue
            verdict = _cut_short_by_next_frame(buf, total)
            if verdict is None and not final:
                return  # wait: a frame that may have cut this one short is still arriving
            if verdict:
                counters.truncated += 1
            else:
                counters.bad_fcs += 1
            del buf[:1]


def _cut_short_by_next_frame(buf: bytearray, total: int) -> bool | None:
    """Whether a valid frame starts inside the failed frame `buf[:total]` (then the failed frame
    was truncated rather than corrupted); None if that cannot be told until more bytes arrive."""
    undecided = False
    position = buf.find(SOF, 1, total)
    while position >= 0:
        if position + 1 < len(buf):
            length = buf[position + 1]
            end = position + length + FRAME_OVERHEAD
            if length <= MAX_DATA_LEN:
                if end <= len(buf):
                    if buf[end - 1] == fcs(buf[position + 1:end - 1]):
                        return True
                else:
                    undecided = True
        else:
            undecided = True
        position = buf.find(SOF, position + 1, total)
    return None if undecided else False


class AfIncomingMsg(NamedTuple):
    """AF_INCOMING_MSG: application data a ZigBee node sent to the coordinator."""

    group_id: int
    cluster_id: int
    src_addr: int
    src_endpoint: int
    dst_endpoint: int
    was_broadcast: int
    link_quality: int
    security_use: int
    timestamp: int
    trans_seq: int
    data: bytes
    mac_src_addr: int | None = None  # newer stacks (20 + Len layout) only
    radius: int | None = None


_AF_HEADER = struct.Struct("<HHHBBBBBIBB")  # 17 bytes, up to and including Len
_AF_TRAILER = struct.Struct("<HB")  # MacSrcAddr, Radius


def decode_af_incoming_msg(data: bytes) -> AfIncomingMsg:
    """The AF_INCOMING_MSG in the data of an MT frame; MtError if its length fits neither layout."""
    if len(data) < _AF_HEADER.size:
        raise MtError(f"AF_INCOMING_MSG of {len(data)} bytes is shorter than its "
                      f"{_AF_HEADER.size}-byte header")
    fields = _AF_HEADER.unpack_from(data)
    payload_len = fields[-1]
    end = _AF_HEADER.size + payload_len
    payload = bytes(data[_AF_HEADER.size:end])
    if len(data) == end:
        return AfIncomingMsg(*fields[:-1], payload)
    if len(data) == end + _AF_TRAILER.size:
        mac_src_addr, radius = _AF_TRAILER.unpack_from(data, end)
        return AfIncomingMsg(*fields[:-1], payload, mac_src_addr, radius)
    raise MtError(f"AF_INCOMING_MSG is {len(data)} bytes but its Len {payload_len} implies "
                  f"{end} or {end + _AF_TRAILER.size}")


def encode_af_incoming_msg(msg: AfIncomingMsg) -> bytes:
    """Frame data of `msg`; the 20 + Len layout when it has `mac_src_addr` and `radius`."""
    data = _AF_HEADER.pack(msg.group_id, msg.cluster_id, msg.src_addr, msg.src_endpoint,
                           msg.dst_endpoint, msg.was_broadcast, msg.link_quality,
                           msg.security_use, msg.timestamp, msg.trans_seq, len(msg.data)) + msg.data
    if msg.mac_src_addr is not None or msg.radius is not None:
        data += _AF_TRAILER.pack(msg.mac_src_addr or 0, msg.radius or 0)
    return data


def af_incoming_frame(msg: AfIncomingMsg) -> bytes:
    """A complete MT frame carrying `msg` (what a coordinator writes on its UART)."""
    return encode_frame(CMD0_AF_AREQ, CMD1_AF_INCOMING_MSG, encode_af_incoming_msg(msg))


class RssPayload(NamedTuple):
    """A decoded 0xFC01/0xFC02 payload. `readings` holds only physical readings as (address,
    rss_dbm) pairs; `out_of_range` counts the pairs that were not readings (>= 0 or < -120 dBm)."""

    version: int
    beacon_seq: int
    readings: list[tuple[int, int]]
    out_of_range: int


_PAYLOAD_HEADER = struct.Struct("<BHB")
_READING = struct.Struct("<Hb")


def decode_rss_payload(data: bytes) -> RssPayload:
    """The cofuse RSS payload in AF_INCOMING_MSG data; MtError on a wrong version or length."""
    if len(data) < _PAYLOAD_HEADER.size:
        raise MtError(f"RSS payload of {len(data)} bytes is shorter than its header")
    version, beacon_seq, count = _PAYLOAD_HEADER.unpack_from(data)
    if version != PAYLOAD_VERSION:
        raise MtError(f"RSS payload version {version}; this reader knows {PAYLOAD_VERSION}")
    expected = _PAYLOAD_HEADER.size + count * _READING.size
    if len(data) != expected:
        raise MtError(f"RSS payload is {len(data)} bytes but its count {count} implies {expected}")
    readings, out_of_range = [], 0
    for address, rss in _READING.iter_unpack(data[_PAYLOAD_HEADER.size:]):
        if RSS_MIN <= rss < RSS_MAX_EXCLUSIVE:
            readings.append((address, rss))
        else:
            out_of_range += 1
    return RssPayload(version, beacon_seq, readings, out_of_range)


def encode_rss_payload(beacon_seq: int, readings: list[tuple[int, int]]) -> bytes:
    """The cofuse RSS payload (readings as (address, rss_dbm) with rss an int8)."""
    if len(readings) > 255:
        raise MtError(f"{len(readings)} readings; a payload holds at most 255")
    header = _PAYLOAD_HEADER.pack(PAYLOAD_VERSION, beacon_seq & 0xFFFF, len(readings))
    return header + b"".join(_READING.pack(address, rss) for address, rss in readings)
