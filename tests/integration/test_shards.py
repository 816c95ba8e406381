"""Sharded fusers: several `cofuse fuse` instances share a site's formations by rendezvous hashing
over their liveliness tokens, and a formation that moves continues from its last estimate (kept
by the router). Real router, real fuser processes, a 100-formation load published by the test."""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import msgspec
import numpy as np
import pytest
from cofuse.services.fuse.shards import owner
from cofuse.shared import keys
from cofuse.shared.messages import Estimate, PathLossModelMsg, RssBatch, encode
from cofuse.shared.pathloss import LogDistance

from .conftest import Collector, poll, wait_alive, wait_health

pytestmark = pytest.mark.integration

SITE = "shards"
FORMATIONS = [f"f{k:03d}" for k in range(100)]
RNS = np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 9.0], [0.0, 9.0], [6.0, 4.5]])
MODEL = LogDistance(A=-45.0, n=2.0, sigma=2.0)
PERIOD_NS = 100_000_000


def write_site(path) -> None:
    site = {"site": SITE, "dim": 2,
            "reference_nodes": [{"name": f"rn{j}", "address": 1 + j, "position": p}
                                for j, p in enumerate(RNS.tolist())],
            "mobile_nodes": [{"name": f"{f}-tag", "address": 100 + k}
                             for k, f in enumerate(FORMATIONS)],
            "formations": [{"name": f, "nodes": [f"{f}-tag"], "body_offsets": [[0.0, 0.0]]}
                           for f in FORMATIONS]}
    path.write_bytes(msgspec.toml.encode(site))


def where(k: int, t_ns: int) -> np.ndarray:
    """Formation k walks a circle of 3 m radius at 0.5 m/s about the hall's centre."""
    phase = 2 * np.pi * k / len(FORMATIONS) + 0.5 / 3.0 * t_ns * 1e-9
    return np.array([6.0, 4.5]) + 3.0 * np.array([np.cos(phase), np.sin(phase)])


class Load(threading.Thread):
    """Every formation's beacon at 10 Hz (one node, five anchors, 2 dB noise), spread over the
    period, on the keys `cofuse ingest` uses."""

    def __init__(self, session) -> None:
        super().__init__(daemon=True)
        self.session = session
        self.stop = threading.Event()
        self.rng = np.random.default_rng(7)

    def run(self) -> None:
        publishers = [self.session.declare_publisher(keys.rss(SITE, f, "gw")) for f in FORMATIONS]
        seq = 0
        next_round = time.time_ns()
        while not self.stop.is_set():
            for k, f in enumerate(FORMATIONS):
                t = time.time_ns()
                d = np.linalg.norm(RNS - where(k, t), axis=1)
                rss = MODEL.mean_rss(d) + self.rng.normal(0, MODEL.sigma, d.size)
                publishers[k].put(encode(RssBatch(
                    t_ns=t, gateway="gw", formation=f, node=f"{f}-tag", beacon_seq=seq % 65536,
                    rn=[f"rn{j}" for j in range(len(RNS))], rss_dbm=rss.tolist())))
            seq += 1
            next_round += PERIOD_NS
            self.stop.wait(max(0.0, (next_round - time.time_ns()) * 1e-9))


@pytest.fixture
def deployment(tmp_path, router, launch, session):
    site_file = tmp_path / "site.toml"
    write_site(site_file)
    model_file = tmp_path / "model.json"
    model_file.write_bytes(msgspec.json.encode(PathLossModelMsg(
        t_ns=1, kind="log", A=MODEL.A, n=MODEL.n, sigma=MODEL.sigma, n_samples=1,
        residual_sigma=MODEL.sigma, fitted_at_ns=1)))

    def fuser(instance: str):
        return launch("fuse", "--site-config", site_file, "--model", model_file, "--instance",
                      instance, "--connect", router.endpoint, "--health-period", "0.5")

    estimates = Collector(session, keys.estimate(SITE), Estimate)
    load = Load(session)
    load.start()
    yield fuser, estimates
    load.stop.set()
    load.join(5)
    estimates.close()


def by_formation(messages) -> dict[str, list[Estimate]]:
    out = defaultdict(list)
    for m in messages:
        out[m.formation].append(m)
    return out


def test_fusers_share_the_formations_and_a_dead_ones_move_on_from_their_last_estimate(
        deployment, session):
    fuser, estimates = deployment
    a, b = fuser("a"), fuser("b")
    for instance, process in (("a", a), ("b", b)):
        assert wait_alive(session, keys.shard(SITE, "fuse", instance), 30), process.output()
    owners = {f: owner(f, ["a", "b"]) for f in FORMATIONS}
    assert 20 < sum(o == "a" for o in owners.values()) < 80

    def every_formation_by_its_owner(messages, since_ns=0, owner_of=owners):
        seen = {(m.formation, m.fuser) for m in messages if m.t_ns > since_ns}
        return all((f, o) in seen for f, o in owner_of.items())

    assert estimates.wait_for(every_formation_by_its_owner, 30), "not every formation fused"
    for instance, expected in (("a", "a"), ("b", "b")):
        count = sum(o == expected for o in owners.values())
        assert wait_health(session, SITE, "fuse", instance,
                           lambda c: c.get("formations_owned") == count, 10)

    # SIGKILL a: b takes its formations over and continues their tracks.
    moved = [f for f, o in owners.items() if o == "a"]
    a.kill()
    killed_ns = time.time_ns()
    after = {f: "b" for f in FORMATIONS}
    assert estimates.wait_for(lambda ms: every_formation_by_its_owner(ms, killed_ns, after), 30)
    tracks = by_formation(estimates.snapshot())
    for f in moved:
        before = [m for m in tracks[f] if m.fuser == "a"]
        # (b fused every formation for the moments before a was ready: not a move.)
        taken = [m for m in tracks[f] if m.fuser == "b" and before and m.t_ns > before[-1].t_ns]
        assert before and taken, f
        first = taken[0]
        # Estimates again within 3 s of message time, continuing the last track.
        assert first.t_ns - before[-1].t_ns < 3_000_000_000, f
        assert first.track_start == "resumed", (f, first.track_start)
        gap = np.linalg.norm(np.subtract(first.position, before[-1].position))
        assert gap < 1.0, (f, gap)

    # A third fuser joins: its share moves to it, no formation unfused for more than 1 s.
    joined_ns = time.time_ns()
    fuser("c")
    assert wait_alive(session, keys.shard(SITE, "fuse", "c"), 30)
    final = {f: owner(f, ["b", "c"]) for f in FORMATIONS}
    ready_ns = time.time_ns()
    assert estimates.wait_for(lambda ms: every_formation_by_its_owner(ms, ready_ns, final), 30)
    settled_ns = time.time_ns()
    tracks = by_formation(estimates.snapshot())
    for f in FORMATIONS:
        times = sorted({m.t_ns for m in tracks[f] if joined_ns - 2 * 10**9 < m.t_ns < settled_ns})
        assert times and max(np.diff(times), default=0) <= 1_000_000_000, f
    assert poll(lambda: b.process.poll() is None, 1)
