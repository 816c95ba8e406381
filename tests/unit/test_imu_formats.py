"""WT901 packets and raw IMU lines fused with imufusion."""

import math

import numpy as np
import pytest
from cofuse.shared import imu_formats as imu
from scipy.spatial.transform import Rotation


def test_wt901_angle_round_trip_within_one_lsb():
    lsb = math.pi / 32768
    for attitude in [imu.Attitude(0.1, -0.2, 3.0), imu.Attitude(-1.5, 1.2, -3.1),
                     imu.Attitude(0.0, 0.0, 0.0)]:
        packets = imu.Wt901Framer().feed(imu.encode_wt901_angle(attitude))
        assert len(packets) == 1
        decoded = imu.wt901_attitude(packets[0])
        assert np.allclose(decoded, attitude, atol=lsb)


def test_wt901_yaw_wraps_into_plus_minus_pi():
    decoded = imu.wt901_attitude(imu.Wt901Framer().feed(
        imu.encode_wt901_angle(imu.Attitude(0.0, 0.0, 3 * math.pi / 2)))[0])
    assert decoded.yaw == pytest.approx(-math.pi / 2, abs=1e-4)


def test_wt901_known_layout():
    # 0x55 0x53, roll=0x0400 (22.5°), pitch 0, yaw 0, version 0; checksum = sum & 0xFF.
    raw = bytes([0x55, 0x53, 0x00, 0x10, 0, 0, 0, 0, 0, 0])
    raw += bytes([sum(raw) & 0xFF])
    packet = imu.Wt901Framer().feed(raw)[0]
    assert math.degrees(imu.wt901_attitude(packet).roll) == pytest.approx(22.5)


def test_wt901_skips_other_packets_and_resyncs_after_bad_checksum():
    angle = imu.encode_wt901_angle(imu.Attitude(0.1, 0.2, 0.3))
    bad = bytearray(angle)
    bad[-1] ^= 0xFF
    stream = (b"\x00\x01" + imu.encode_wt901_acceleration((0.0, 0.0, 1.0))
              + imu.encode_wt901_angular_rate((1.0, 2.0, 3.0)) + bytes(bad)
              + imu.encode_wt901(0x7F, (0, 0, 0, 0)) + angle)
    framer = imu.Wt901Framer()
    packets = [p for i in range(0, len(stream), 3) for p in framer.feed(stream[i:i + 3])]
    assert [p.kind for p in packets] == [0x51, 0x52, 0x53]
    assert framer.counters.bad_checksum >= 1 and framer.counters.unknown_type == 1
    assert framer.counters.garbage_bytes >= 2
    with pytest.raises(imu.ImuFormatError):
        imu.wt901_attitude(packets[0])


def test_raw_line_parsing():
    sample = imu.parse_raw_imu_line("10,0,0,1,0.5,0,0,20,0,-40")
    assert sample == imu.RawImuSample(10.0, (0.0, 0.0, 1.0), (0.5, 0.0, 0.0), (20.0, 0.0, -40.0))
    assert imu.parse_raw_imu_line("10 0 0 1 0 0 0").magnetometer is None
    assert imu.parse_raw_imu_line("# header") is None and imu.parse_raw_imu_line("") is None
    assert imu.parse_raw_imu_line(imu.format_raw_imu_line(sample)) == sample
    for bad in ["1,2,3", "1,2,3,4,5,6,x", "1,2,3,4,5,6,nan"]:
        with pytest.raises(imu.ImuFormatError):
            imu.parse_raw_imu_line(bad)


def test_raw_line_values_beyond_any_sensor_range_are_rejected():
    assert imu.parse_raw_imu_line("1,16,-16,0,2000,-2000,0,1e5,-1e5,0") is not None
    for bad, sensor in [("4000,1e300,1e300,1e300,1e300,0,0", "accelerometer x"),
                        ("1,0,0,16.5,0,0,0", "accelerometer z"),
                        ("1,0,0,1,0,-2001,0", "gyroscope y"),
                        ("1,0,0,1,0,0,0,0,0,2e5", "magnetometer z")]:
        with pytest.raises(imu.ImuFormatError, match=sensor):
            imu.parse_raw_imu_line(bad)


def test_raw_imu_fusion_reset_restarts_the_startup():
    fusion = imu.RawImuFusion(sample_rate=100.0)
    level = imu.RawImuSample(0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), None)
    for k in range(400):
        fusion.update(level._replace(t_ms=10.0 * k))
    assert fusion.converged
    fusion.reset()
    assert not fusion.converged


def test_line_framer_bounds_long_lines():
    framer = imu.LineFramer(max_line=10)
    assert framer.feed(b"abc\nde") == ["abc"]
    assert framer.feed(b"f\n0123456789012") == ["def"]
    assert framer.feed(b"34\nok\n") == ["ok"]
    assert framer.counters.overlong == 1 and framer.counters.lines == 3


def test_raw_imu_fusion_recovers_attitude():
    rate = 100.0
    fusion = imu.RawImuFusion(rate)
    gravity = np.array([0.0, 0.0, 1.0])
    north = np.array([math.cos(math.radians(60)), 0.0, -math.sin(math.radians(60))]) * 50
    previous = None
    for k in range(600):
        t = k / rate
        truth = (0.1, -0.05, 0.3 + 0.2 * t)
        rotation = Rotation.from_euler("ZYX", truth[::-1])
        rate_dps = (np.zeros(3) if previous is None
                    else np.degrees((previous.inv() * rotation).as_rotvec()) * rate)
        previous = rotation
        attitude = fusion.update(imu.RawImuSample(
            t * 1000, tuple(rotation.inv().apply(gravity)), tuple(rate_dps),
            tuple(rotation.inv().apply(north))))
    assert fusion.converged
    assert np.allclose(attitude, truth, atol=0.02)
