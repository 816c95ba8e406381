"""Serial output formats of the IMUs on mobile nodes, decoded into attitude (roll, pitch, yaw).

**WitMotion WT901 (and the rest of WitMotion's 0x55 family: JY901, WT61, HWT901B...).** The
sensor streams 11-byte packets `0x55 | TYPE | 4 × int16 little-endian | SUM`, SUM = low byte of
the sum of the first 10 bytes. Types used here:

| TYPE | content                               | scale                         |
|------|---------------------------------------|-------------------------------|
| 0x51 | acceleration x, y, z, temperature     | value / 32768 × 16 g; T / 100 °C |
| 0x52 | angular rate x, y, z, (voltage or T)  | value / 32768 × 2000 °/s      |
| 0x53 | roll, pitch, yaw, (version or T)      | value / 32768 × 180 °         |

Other types (0x50 time, 0x54 magnetometer, 0x59 quaternion, ...) are checksummed and skipped.
The WT901's own fusion produces the angles (Z-Y-X Euler, x forward / y left / z up once mounted
that way on the carrier); yaw is relative to magnetic north in 9-axis mode or to the power-up
heading in 6-axis mode, which is why `cofuse attitude` has `--yaw-offset`.

**Raw IMU text lines.** For boards that print their raw sensors (an MPU-9250/ICM-20948/BNO055 in
raw mode behind a microcontroller), one ASCII line per sample:

    t_ms,ax,ay,az,gx,gy,gz[,mx,my,mz]\\n

`t_ms` the sensor's clock in milliseconds (only differences are used), accelerometer in g,
gyroscope in °/s, magnetometer in any unit (µT typically; only its direction matters), all in the
body frame (x forward, y left, z up). Fields are separated by commas or whitespace; empty lines
and lines starting with `#` are ignored. A line with a value no such sensor can report (beyond
±16 g, ±2000 °/s, or a magnetometer axis beyond ±100 000, which fits µT, mG, nT and raw 16-bit
counts alike) is rejected like a malformed one: one such line would otherwise drive the AHRS to
NaN for good. Without a magnetometer, yaw is the integrated gyro
(it drifts). `RawImuFusion` fuses them with imufusion's AHRS (x-io's Fusion) in its NWU
convention: yaw 0 means body x pointing to magnetic north, yaw growing counter-clockwise seen from
above. `cofuse attitude --yaw-offset` (the site-frame angle of magnetic north, counter-clockwise
from the site's x axis) turns that into the site frame.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

import imufusion
import numpy as np

WT901_HEADER = 0x55
WT901_PACKET_LEN = 11
WT901_ACCELERATION = 0x51
WT901_ANGULAR_RATE = 0x52
WT901_ANGLE = 0x53
WT901_KNOWN_TYPES = range(0x50, 0x5B)  # 0x50 time ... 0x5A GPS accuracy

_WT901_VALUES = struct.Struct("<4h")
_ANGLE_SCALE = math.pi / 32768.0  # 180° full scale, in radians
_ACCELERATION_SCALE = 16.0 / 32768.0  # g
_ANGULAR_RATE_SCALE = 2000.0 / 32768.0  # °/s

RAW_ACCELEROMETER_RANGE = 16.0  # g per axis: the widest range of MEMS IMUs (MPU-9250, ICM-20948)
RAW_GYROSCOPE_RANGE = 2000.0  # °/s per axis, likewise
RAW_MAGNETOMETER_RANGE = 100_000.0  # any unit per axis: Earth ~50 µT = 500 mG = 50 000 nT


class ImuFormatError(ValueError):
    """A line or packet that is not in the expected IMU format."""


class Attitude(NamedTuple):
    """Z-Y-X Euler angles in radians (R = Rz(yaw)·Ry(pitch)·Rx(roll))."""

    roll: float
    pitch: float
    yaw: float


class Wt901Packet(NamedTuple):
    kind: int
    values: tuple[int, int, int, int]


def _checksum(data: bytes | bytearray | memoryview) -> int:
    return sum(data) & 0xFF


def encode_wt901(kind: int, values: tuple[int, int, int, int]) -> bytes:
    """One WT901 packet of `kind` with four raw int16 values."""
    body = bytes((WT901_HEADER, kind)) + _WT901_VALUES.pack(*values)
    return body + bytes((_checksum(body),))


def _to_int16(value: float, scale: float) -> int:
    return max(-32768, min(32767, round(value / scale)))


def _wrap(angle: float) -> float:
    """`angle` in [-π, π): the WT901 reports angles in ±180°."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def encode_wt901_angle(attitude: Attitude, version: int = 0) -> bytes:
    return encode_wt901(WT901_ANGLE, (*(_to_int16(_wrap(a), _ANGLE_SCALE) for a in attitude),
                                      version))


def encode_wt901_acceleration(acceleration_g: tuple[float, float, float],
                              temperature_c: float = 25.0) -> bytes:
    return encode_wt901(WT901_ACCELERATION,
                        (*(_to_int16(a, _ACCELERATION_SCALE) for a in acceleration_g),
                         round(temperature_c * 100)))


def encode_wt901_angular_rate(rate_dps: tuple[float, float, float]) -> bytes:
    return encode_wt901(WT901_ANGULAR_RATE,
                        (*(_to_int16(w, _ANGULAR_RATE_SCALE) for w in rate_dps), 0))


def wt901_attitude(packet: Wt901Packet) -> Attitude:
    """The angles of a 0x53 packet, in radians; an int16 × 180°/32768 is within ±180° by
    construction, so no angle can be out of range (the checksum guards against corruption)."""
    if packet.kind != WT901_ANGLE:
        raise ImuFormatError(f"WT901 packet 0x{packet.kind:02X} is not an angle packet (0x53)")
    roll, pitch, yaw, _version = packet.values
    return Attitude(roll * _ANGLE_SCALE, pitch * _ANGLE_SCALE, yaw * _ANGLE_SCALE)


@dataclass
class Wt901Counters:
    packets: int = 0
    bad_checksum: int = 0
    unknown_type: int = 0
    garbage_bytes: int = 0


@dataclass
class Wt901Framer:
    """Incremental WT901 packet parser; keeps fewer than 11 bytes between calls. After a bad
    checksum it resynchronises on the next 0x55 after the failed packet's header."""

    counters: Wt901Counters = field(default_factory=Wt901Counters)
    _buffer: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Wt901Packet]:
        packets: list[Wt901Packet] = []
        view = memoryview(data)
        for start in range(0, len(view), 4096):
            self._buffer += view[start:start + 4096]
            self._parse(packets)
        return packets

    def _parse(self, packets: list[Wt901Packet]) -> None:
        buf, counters = self._buffer, self.counters
        while True:
            start = buf.find(WT901_HEADER)
            if start < 0:
                counters.garbage_bytes += len(buf)
                buf.clear()
                return
            if start:
                counters.garbage_bytes += start
                del buf[:start]
            if len(buf) < WT901_PACKET_LEN:
                return
            if buf[WT901_PACKET_LEN - 1] != _checksum(buf[:WT901_PACKET_LEN - 1]):
                counters.bad_checksum += 1
                del buf[:1]
                continue
            kind = buf[1]
            if kind in WT901_KNOWN_TYPES:
                packets.append(Wt901Packet(kind, _WT901_VALUES.unpack_from(buf, 2)))
                counters.packets += 1
            else:
                counters.unknown_type += 1
            del buf[:WT901_PACKET_LEN]


@dataclass
class LineCounters:
    lines: int = 0
    overlong: int = 0


@dataclass
class LineFramer:
    """Splits a byte stream into text lines, keeping at most `max_line` bytes; a longer line
    (a line-less stream, or the wrong baud rate) is discarded and counted."""

    max_line: int = 256
    counters: LineCounters = field(default_factory=LineCounters)
    _buffer: bytearray = field(default_factory=bytearray, repr=False)
    _discarding: bool = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[str]:
        lines: list[str] = []
        parts = bytes(data).split(b"\n")
        for i, part in enumerate(parts):
            line_ends = i < len(parts) - 1
            if self._discarding:
                self._discarding = not line_ends
                continue
            if len(self._buffer) + len(part) > self.max_line:
                self.counters.overlong += 1
                self._buffer.clear()
                self._discarding = not line_ends
                continue
            self._buffer += part
            if line_ends:
                lines.append(self._buffer.decode("ascii", errors="replace").strip())
                self._buffer.clear()
                self.counters.lines += 1
        return lines


class RawImuSample(NamedTuple):
    t_ms: float
    accelerometer: tuple[float, float, float]  # g
    gyroscope: tuple[float, float, float]  # °/s
    magnetometer: tuple[float, float, float] | None  # any unit


_SEPARATORS = re.compile(r"[,\s]+")


def parse_raw_imu_line(line: str) -> RawImuSample | None:
    """The sample on one raw IMU line; None for a blank or comment line; ImuFormatError else."""
    line = line.strip()
    if not line or line.startswith("#"):
        return None
    fields = _SEPARATORS.split(line)
    if len(fields) not in (7, 10):
        raise ImuFormatError(f"raw IMU line has {len(fields)} fields; expected 7 "
                             "(t_ms, accelerometer, gyroscope) or 10 (plus magnetometer)")
    try:
        values = [float(f) for f in fields]
    except ValueError as exc:
        raise ImuFormatError(f"raw IMU line has a non-number: {exc}") from None
    if not all(math.isfinite(v) for v in values):
        raise ImuFormatError("raw IMU line has a NaN or infinite value")
    _check_range("accelerometer", values[1:4], RAW_ACCELEROMETER_RANGE, "g")
    _check_range("gyroscope", values[4:7], RAW_GYROSCOPE_RANGE, "°/s")
    _check_range("magnetometer", values[7:10], RAW_MAGNETOMETER_RANGE, "")
    mag = tuple(values[7:10]) if len(values) == 10 else None
    return RawImuSample(values[0], tuple(values[1:4]), tuple(values[4:7]), mag)


def _check_range(sensor: str, values: list[float], limit: float, unit: str) -> None:
    for axis, value in zip("xyz", values):
        if abs(value) > limit:
            raise ImuFormatError(f"raw IMU line has {sensor} {axis} = {value:g}, beyond "
                                 f"±{limit:g}{' ' + unit if unit else ''}")


def format_raw_imu_line(sample: RawImuSample) -> str:
    """The line for `sample` (the simulator writes these)."""
    values = [*sample.accelerometer, *sample.gyroscope]
    if sample.magnetometer is not None:
        values += sample.magnetometer
    return ",".join([f"{sample.t_ms:.3f}", *(f"{v:.6g}" for v in values)]) + "\n"


class RawImuFusion:
    """Attitude from raw accelerometer/gyroscope(/magnetometer) samples with imufusion's AHRS.

    The sample period comes from the samples' own clock (`t_ms` differences), falling back to
    `1 / sample_rate` for the first sample or a clock that jumps. `converged` is false during
    the AHRS's start-up (about 3 s of high-gain convergence), when the attitude is not yet usable.
    """

    def __init__(self, sample_rate: float = 100.0, gain: float = 0.5) -> None:
        self.sample_rate = sample_rate
        self._ahrs = imufusion.Ahrs()
        self._ahrs.set_settings(imufusion.AhrsSettings(
            sample_rate=sample_rate, convention=imufusion.CONVENTION_NWU, gain=gain,
            gyroscope_range=2000.0, acceleration_rejection=10.0, magnetic_rejection=10.0,
            rejection_timeout=int(5 * sample_rate)))
        self._last_t_ms: float | None = None

    def update(self, sample: RawImuSample) -> Attitude:
        period = 1.0 / self.sample_rate
        if self._last_t_ms is not None:
            dt = (sample.t_ms - self._last_t_ms) / 1000.0
            if 0.0 < dt < 10.0 * period:
                period = dt
        self._last_t_ms = sample.t_ms
        self._ahrs.set_sample_period(period)
        gyroscope = np.array(sample.gyroscope, dtype=float)
        accelerometer = np.array(sample.accelerometer, dtype=float)
        if sample.magnetometer is None:
            self._ahrs.update_no_magnetometer(gyroscope, accelerometer)
        else:
            self._ahrs.update(gyroscope, accelerometer, np.array(sample.magnetometer, dtype=float))
        roll, pitch, yaw = np.radians(imufusion.quaternion_to_euler(self._ahrs.get_quaternion()))
        return Attitude(float(roll), float(pitch), float(yaw))

    def reset(self) -> None:
        """Start the AHRS over (with its start-up), e.g. after it produced an unusable attitude."""
        self._ahrs.restart()
        self._last_t_ms = None

    @property
    def converged(self) -> bool:
        return not self._ahrs.get_flags().startup
