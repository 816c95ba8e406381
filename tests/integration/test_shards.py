"""Sharded fusers: several `cofuse fuse` instances share a site's formations by rendezvous hashing
over their liveliness tokens, and a formation that moves continues from its last estimate (kept
by the router). Real router, real fuser processes, a 100-formation load published by the test (issue 10's acceptance):
enough to share, light enough that one fuser keeps up on a loaded 2-core machine (how many
formations a fuser can take is a benchmark's question, not this test's)."""

from __future__ import annotations

import bisect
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
from cofuse.shared.tracking.formation import DEFAULT_RESTART_AFTER_NS

from .conftest import (
    Collector,
    Stopwatch,
    lossless_publisher,
    poll,
    wait_alive,
    wait_health,
)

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
    period, on the keys `cofuse ingest` uses; `sent[f]` holds the times of f's beacons."""

    def __init__(self, session) -> None:
        super().__init__(daemon=True)
        self.session = session
        self.stop = threading.Event()
        self.rng = np.random.default_rng(7)
        self.sent: dict[str, list[int]] = defaultdict(list)

    def run(self) -> None:
        publishers = [lossless_publisher(self.session, keys.rss(SITE, f, "gw"))
                      for f in FORMATIONS]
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
                self.sent[f].append(t)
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
    yield fuser, estimates, load.sent
    load.stop.set()
    load.join(5)
    estimates.close()


def beacons_between(sent: list[int], after_ns: int, before_ns: int) -> int:
    """How many of `sent` (beacon times, in order) lie strictly between two moments: rounds not
    fused between two estimates. Counted in beacons rather than message time, so that a pause of
    this test's own publishing thread on a loaded machine is not taken for one of the fusers."""
    return bisect.bisect_left(sent, before_ns) - bisect.bisect_right(sent, after_ns)


def by_formation(messages) -> dict[str, list[Estimate]]:
    out = defaultdict(list)
    for m in messages:
        out[m.formation].append(m)
    return out


def test_fusers_share_the_formations_and_a_dead_ones_move_on_from_their_last_estimate(
        deployment, session):
    fuser, estimates, sent = deployment
    a, b = fuser("a"), fuser("b")
    for instance, process in (("a", a), ("b", b)):
        assert wait_alive(session, keys.shard(SITE, "fuse", instance), 60), process.output()
    owners = {f: owner(f, ["a", "b"]) for f in FORMATIONS}
    assert len(FORMATIONS) / 5 < sum(o == "a" for o in owners.values()) < len(FORMATIONS) * 4 / 5

    def every_formation_by_its_owner(messages, since_ns=0, owner_of=owners):
        seen = {(m.formation, m.fuser) for m in messages if m.t_ns > since_ns}
        return all((f, o) in seen for f, o in owner_of.items())

    assert estimates.wait_for(every_formation_by_its_owner, 60), "not every formation fused"
    for instance, expected in (("a", "a"), ("b", "b")):
        count = sum(o == expected for o in owners.values())
        assert wait_health(session, SITE, "fuse", instance,
                           lambda c: c.get("formations_owned") == count, 30)

    # SIGKILL a: b takes its formations over and continues their tracks.
    moved = [f for f, o in owners.items() if o == "a"]
    takeover = Stopwatch()
    until_kill = len(estimates.snapshot())
    a.kill()
    killed_ns = time.time_ns()
    after = {f: "b" for f in FORMATIONS}
    assert estimates.wait_for(lambda ms: every_formation_by_its_owner(ms, killed_ns, after), 60)
    takeover.stop()
    tracks = by_formation(estimates.snapshot())
    # (b fused every formation for the moments before a was ready: not a move.)
    taken_over = by_formation(m for m in estimates.snapshot()[until_kill:] if m.fuser == "b")
    for f in moved:
        before = [m for m in tracks[f] if m.fuser == "a"]
        assert before and taken_over[f], f
        first, last = taken_over[f][0], before[-1]
        # Estimates again within 3 s of 10 Hz beacons (of an idle machine: on a loaded one b
        # has a backlog to fuse first, and a had one when it died) ...
        unfused = beacons_between(sent[f], last.t_ns, first.t_ns)
        assert unfused < 10 * 3.0 * takeover.slowdown, (f, unfused, str(takeover))
        if first.t_ns - last.t_ns > DEFAULT_RESTART_AFTER_NS:
            # ... which, on a machine loaded enough, is after the silence that starts a track
            # afresh.
            assert first.track_start == "silence", (f, first.track_start)
            continue
        # ... continuing the last track: the estimate moved on from a's last one as the
        # formation did, within 1 m, when b took over within a second (as on an idle machine);
        # over longer gaps the two estimates' errors are no longer alike.
        assert first.track_start == "resumed", (f, first.track_start)
        k = FORMATIONS.index(f)
        gap = np.linalg.norm(np.subtract(first.position, last.position)
                             - (where(k, first.t_ns) - where(k, last.t_ns)))
        assert gap < 1.0 or first.t_ns - last.t_ns > 1_000_000_000, (f, gap)

    # A third fuser joins: its share moves to it, no formation unfused for more than 1 s (9
    # beacons at 10 Hz between two estimates, on an idle machine).
    joined_ns = time.time_ns()
    handover = Stopwatch()
    fuser("c")
    assert wait_alive(session, keys.shard(SITE, "fuse", "c"), 60)
    final = {f: owner(f, ["b", "c"]) for f in FORMATIONS}
    ready_ns = time.time_ns()
    assert estimates.wait_for(lambda ms: every_formation_by_its_owner(ms, ready_ns, final), 60)
    settled_ns = time.time_ns()
    handover.stop()
    tracks = by_formation(estimates.snapshot())
    for f in FORMATIONS:
        times = sorted({m.t_ns for m in tracks[f] if joined_ns - 2 * 10**9 < m.t_ns < settled_ns})
        assert times, f
        unfused = max(beacons_between(sent[f], a, b) for a, b in zip(times, times[1:]))
        assert unfused <= 9 * handover.slowdown, (f, unfused, str(handover))
    assert poll(lambda: b.process.poll() is None, 1)
