"""`cofuse viz` against a real router: what it records from published messages (at their own
timestamps), what it drops, how it stops; and the geometry of the uncertainty it draws."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import defaultdict

import numpy as np
import pytest
from cofuse.services.viz.scene import covariance_ellipse, covariance_ellipsoid
from cofuse.shared import keys
from cofuse.shared.messages import (
    Estimate,
    GroundTruth,
    PathLossModelMsg,
    RssBatch,
    encode,
)
from cofuse.shared.site import load_site
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from .conftest import (
    COFUSE,
    REPO,
    SITE_FILE,
    Publisher,
    poll,
    stops_cleanly,
    wait_alive,
    wait_health,
)

SITE = load_site(SITE_FILE)
RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")
T0 = 1_800_000_000_000_000_000
PERIOD = 100_000_000
BEACONS = 30


def rrd_entities(path) -> dict[str, dict]:
    """entity path -> {"rows": n, "columns": set, "times": sorted ns of the `time` timeline}."""
    from rerun.chunk import RrdReader

    found: dict[str, dict] = defaultdict(lambda: {"rows": 0, "columns": set(), "times": []})
    for chunk in RrdReader(str(path)).stream():
        entry = found[chunk.entity_path]
        batch = chunk.to_record_batch()
        entry["rows"] += chunk.num_rows
        entry["columns"] |= set(batch.schema.names)
        if "time" in batch.schema.names:
            entry["times"] += batch.column("time").cast("int64").to_pylist()
    for entry in found.values():
        entry["times"].sort()
    return dict(found)


def messages(k: int):
    t_ns = T0 + k * PERIOD
    x = 1.0 + 0.05 * k
    truth = GroundTruth(t_ns=t_ns - 2_000_000, formation="cart1", position=[x, 3.0],
                        velocity=[0.5, 0.0], node=["mn1a", "mn1b"],
                        node_position=[[x, 3.0], [x, 2.5]], roll=0.0, pitch=0.0, yaw=0.0)
    covariance = np.diag([0.04, 0.01, 0.1, 0.1])
    covariance[0, 1] = covariance[1, 0] = 0.01
    estimate = Estimate(t_ns=t_ns, formation="cart1", position=[x + 0.3, 3.0],
                        velocity=[0.5, 0.0], covariance=covariance.ravel().tolist(),
                        covariance_dim=4, node=["mn1a", "mn1b"],
                        node_position=[[x + 0.3, 3.0], [x + 0.3, 2.5]], readings_used=20,
                        readings_rejected=0)
    rss = RssBatch(t_ns=t_ns, gateway="gw0", formation="cart1", node="mn1a", beacon_seq=k,
                   rn=["rn01", "rn03"], rss_dbm=[-50.0 - k % 3, -60.0])
    return truth, estimate, rss


@pytest.mark.integration
def test_viz_records_what_is_published_at_the_messages_time(launch, router, session, tmp_path):
    recording = tmp_path / "viz.rrd"
    viz = launch("viz", "--save", recording, "--site-config", SITE_FILE, "--connect",
                 router.endpoint, "--health-period", "0.3")
    # Its first Health comes from its loop, after its subscriptions, on the same link: once it is
    # here the router has them (its liveliness token comes before them, and a model put then
    # was lost on a loaded machine).
    assert wait_health(session, SITE.site, "viz", "main", lambda c: True, 60), viz.output()
    put = Publisher(session).put
    model = PathLossModelMsg(t_ns=T0, kind="log", A=-37.3, n=1.92, sigma=3.0, n_samples=500,
                             residual_sigma=3.1, fitted_at_ns=T0, rx_offsets={"rn01": 0.5})
    put(keys.calibration_model(SITE.site), encode(model))
    # Samples on different keys may be delivered in any order: the truth goes first, as it does
    # in a live pipeline, where the estimate of a beacon comes through ingest and the fuser.
    for k in range(BEACONS):
        put(keys.truth(SITE.site, "cart1"), encode(messages(k)[0]))
    assert wait_health(session, SITE.site, "viz", "main",
                       lambda c: c.get("truths") == BEACONS, 60), viz.output()
    for k in range(BEACONS):
        _, estimate, rss = messages(k)
        put(keys.estimate(SITE.site, "cart1"), encode(estimate))
        put(keys.rss(SITE.site, "cart1", "gw0"), encode(rss))
    put(keys.estimate(SITE.site, "cart1"), b"\x93not an estimate")
    _, stray, _ = messages(0)
    put(keys.estimate(SITE.site, "nowhere"), encode(Estimate(**{
        **{f: getattr(stray, f) for f in stray.__struct_fields__}, "formation": "nowhere"})))
    put(keys.estimate(SITE.site, "cart1"), encode(Estimate(**{
        **{f: getattr(stray, f) for f in stray.__struct_fields__}, "position": [1.0, 2.0, 3.0],
        "velocity": [0.0, 0.0, 0.0], "covariance": [0.0] * 36, "covariance_dim": 6,
        "node_position": [[1.0, 2.0, 3.0], [1.0, 2.0, 3.5]]})))
    health = wait_health(session, SITE.site, "viz", "main",
                         lambda c: c.get("estimates") == BEACONS and c.get("malformed") == 1
                         and c.get("unknown") == 1 and c.get("wrong_dimension") == 1
                         and c.get("rss_batches") == BEACONS, 60)
    assert health is not None, viz.output()
    stops_cleanly(viz)

    verify = subprocess.run([RERUN, "rrd", "verify", str(recording)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    entities = rrd_entities(recording)
    times = [T0 + k * PERIOD for k in range(BEACONS)]
    for entity in ("/world/cart1/estimate", "/world/cart1/covariance", "/world/cart1/trail",
                   "/rss/cart1/mn1a"):
        assert entities[entity]["times"] == times, entity
    assert entities["/world/cart1/truth"]["times"] == [t - 2_000_000 for t in times]
    assert entities["/error/cart1"]["times"] == times
    assert entities["/world/reference_nodes"]["rows"] == 1  # static
    assert "Points2D:labels" in entities["/world/reference_nodes"]["columns"]
    assert "TextDocument:text" in entities["/calibration/model"]["columns"]
    assert not any("log_time" in e["columns"] for e in entities.values()), "wall clock logged"
    assert "/world/nowhere/estimate" not in entities


def test_the_error_series_is_the_distance_to_the_truth_at_the_estimate_time(tmp_path):
    import rerun as rr
    from cofuse.services.viz.scene import SceneLogger

    recording = rr.RecordingStream("cofuse-test")
    recording.save(tmp_path / "scene.rrd")
    scene = SceneLogger(recording, SITE)
    errors = []
    for k in range(5):
        truth, estimate, _ = messages(k)
        scene.truth(truth)
        errors.append(scene.estimate(estimate))
    scene.flush()
    recording.flush()
    recording.disconnect()
    # The truth is 2 ms older than each estimate: carried forward 1 mm at 0.5 m/s.
    assert errors == pytest.approx([0.3 - 0.001] * 5)
    from rerun.chunk import RrdReader
    values = [v for chunk in RrdReader(str(tmp_path / "scene.rrd")).stream()
              if chunk.entity_path == "/error/cart1"
              for v in chunk.to_record_batch().to_pydict().get("Scalars:scalars", []) if v]
    assert [v[0] for v in values] == pytest.approx(errors)


def test_viz_without_a_sink_or_a_display_says_what_to_do():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([*COFUSE, "viz", "--site-config", str(SITE_FILE)], env=env, cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "--save PATH, --connect URL or --serve" in result.stderr


def test_viz_refuses_two_sinks():
    result = subprocess.run([*COFUSE, "viz", "--site-config", str(SITE_FILE), "--serve",
                             "--connect", "rerun+http://127.0.0.1:9876/proxy"], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--connect RERUN_URL cannot be combined" in result.stderr


def test_the_2d_ellipse_is_the_confidence_contour_of_the_covariance():
    covariance = np.array([[0.09, 0.03], [0.03, 0.04]])
    center = np.array([2.0, 1.0])
    scale = float(np.sqrt(chi2.ppf(0.95, 2)))
    outline = covariance_ellipse(center, covariance, scale)
    offsets = outline - center
    mahalanobis = np.einsum("ki,ij,kj->k", offsets, np.linalg.inv(covariance), offsets)
    assert np.allclose(mahalanobis, scale ** 2)
    assert np.allclose(outline[0], outline[-1])  # closed


def test_the_3d_ellipsoid_axes_follow_the_covariance():
    rotation = Rotation.from_euler("zyx", [0.4, -0.2, 0.3])
    axes = np.array([0.5, 0.2, 0.1])
    covariance = rotation.as_matrix() @ np.diag(axes ** 2) @ rotation.as_matrix().T
    half_sizes, quaternion = covariance_ellipsoid(covariance, 2.0)
    turned = Rotation.from_quat(quaternion)
    for axis, half in zip(np.eye(3), half_sizes):
        direction = turned.apply(axis)
        assert direction @ np.linalg.inv(covariance) @ direction * half ** 2 == pytest.approx(4.0)
    assert sorted(half_sizes) == pytest.approx(sorted(2.0 * axes))


def listeners(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp) with a socket listening on `port`."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:  # 0A = LISTEN
                found.add(address)
    return found


@pytest.mark.integration
def test_serve_hosts_a_web_viewer_on_loopback_only_and_takes_it_down(launch, router, session):
    import urllib.request

    from .conftest import free_port

    grpc_port, web_port = free_port(), free_port()
    viz = launch("viz", "--serve", "--grpc-port", grpc_port, "--web-port", web_port,
                 "--site-config", SITE_FILE, "--connect", router.endpoint)
    assert wait_alive(session, keys.alive(SITE.site, "viz", "main"), 60), viz.output()
    assert poll(lambda: listeners(web_port) and listeners(grpc_port), 60), viz.output()
    assert listeners(web_port) == listeners(grpc_port) == {"0100007F"}  # 127.0.0.1
    with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
        assert page.status == 200
    stops_cleanly(viz)
    assert poll(lambda: not listeners(web_port) and not listeners(grpc_port), 30), \
        "the web viewer outlived cofuse viz"
