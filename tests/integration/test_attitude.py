"""`cofuse attitude` reading a real pty: WT901 packets and raw IMU lines become AttitudeSamples."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cofuse.shared import keys
from cofuse.shared.imu_formats import (
    Attitude,
    RawImuSample,
    encode_wt901,
    encode_wt901_acceleration,
    encode_wt901_angle,
    format_raw_imu_line,
)
from cofuse.shared.messages import AttitudeSample
from cofuse.shared.site import load_site
from scipy.spatial.transform import Rotation

from .conftest import SITE_FILE, Collector, poll, wait_alive, wait_health

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
NODE = SITE.formations[1].nodes[0]  # mn2a of cart2


def start_attitude(launch, router, link, fmt, *extra):
    return launch("attitude", "--node", NODE, "--port", link, "--format", fmt,
                  "--site-config", SITE_FILE, "--connect", router.endpoint,
                  "--health-period", "0.2", *extra)


def test_wt901_angles_are_published_and_bad_packets_counted(router, session, launch, make_pty,
                                                            tmp_path):
    link = tmp_path / "imu"
    pty = make_pty(link)
    samples = Collector(session, keys.attitude(SITE.site, "cart2", NODE), AttitudeSample)
    service = start_attitude(launch, router, link, "wt901", "--yaw-offset", "90")
    assert wait_alive(session, keys.alive(SITE.site, "attitude", NODE)), service.output()
    assert wait_health(session, SITE.site, "attitude", NODE, lambda c: c.get("port_opened"))

    corrupted = bytearray(encode_wt901_angle(Attitude(1.0, 1.0, 1.0)))
    corrupted[5] ^= 0x01
    pty.write(b"\x01\x02" + encode_wt901_acceleration((0.0, 0.0, 1.0)) + bytes(corrupted)
              + encode_wt901_angle(Attitude(0.1, -0.2, 0.3)) + encode_wt901(0x7E, (1, 2, 3, 4))
              + encode_wt901_angle(Attitude(0.0, 0.0, 3.0)))

    got = samples.wait_for(lambda messages: messages if len(messages) >= 2 else None, 30)
    assert got is not None, service.output()
    lsb = math.pi / 32768
    assert (got[0].roll, got[0].pitch) == pytest.approx((0.1, -0.2), abs=lsb)
    assert got[0].yaw == pytest.approx(0.3 + math.pi / 2, abs=lsb)  # --yaw-offset 90°
    assert got[1].yaw == pytest.approx(3.0 + math.pi / 2 - 2 * math.pi, abs=lsb)  # wrapped
    assert got[0].formation == "cart2" and got[0].node == NODE
    health = wait_health(session, SITE.site, "attitude", NODE,
                         lambda c: c.get("published", 0) >= 2, 30)
    assert health is not None
    assert health.counters["bad_checksum"] >= 1 and health.counters["unknown_type"] == 1
    assert len(samples.snapshot()) == 2  # the corrupted angle packet never became a sample


def test_raw_imu_lines_are_fused_into_attitude(router, session, launch, make_pty, tmp_path):
    link = tmp_path / "imu"
    pty = make_pty(link)
    samples = Collector(session, keys.attitude(SITE.site, "cart2", NODE), AttitudeSample)
    service = start_attitude(launch, router, link, "raw-imu", "--raw-rate", "100")
    assert wait_alive(session, keys.alive(SITE.site, "attitude", NODE)), service.output()
    assert wait_health(session, SITE.site, "attitude", NODE, lambda c: c.get("port_opened"))

    # A level carrier heading 40° from magnetic north (the site's +x), 5 s of samples at 100 Hz
    # written at once: the AHRS counts samples, so its start-up passes without waiting 5 s.
    rotation = Rotation.from_euler("ZYX", [math.radians(40), 0.0, 0.0])
    field = 50 * np.array([math.cos(math.radians(60)), 0.0, -math.sin(math.radians(60))])
    gravity = tuple(rotation.inv().apply([0.0, 0.0, 1.0]))
    magnetic = tuple(rotation.inv().apply(field))
    lines = b"# t_ms,ax,ay,az,gx,gy,gz,mx,my,mz\nnot,a,sample,line,at,all,!\n"
    lines += b"".join(format_raw_imu_line(RawImuSample(10.0 * k, gravity, (0.0, 0.0, 0.0),
                                                       magnetic)).encode()
                      for k in range(500))
    assert pty.write(lines)
    assert poll(lambda: pty.write(b"") and pty.pending == 0, 30)

    got = samples.wait_for(lambda messages: messages if len(messages) >= 150 else None, 30)
    assert got is not None, service.output()
    assert got[-1].yaw == pytest.approx(math.radians(40), abs=math.radians(1))
    assert got[-1].roll == pytest.approx(0.0, abs=0.01)
    health = wait_health(session, SITE.site, "attitude", NODE,
                         lambda c: c.get("published", 0) >= 150, 30)
    assert health is not None
    assert health.counters["malformed_line"] == 1 and health.counters["ahrs_startup"] >= 250
