"""`cofuse fuse` as a real process on a real router: simulated RSS batches and attitude in,
estimates out; malformed payloads counted without harm; SIGTERM exits 0 within 2 s; killed and
started again, it continues its track from the router's last estimate."""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from cofuse.shared import keys
from cofuse.shared.live_sim import site_scenario
from cofuse.shared.messages import (
    AttitudeSample,
    Estimate,
    PathLossModelMsg,
    RssBatch,
    decode,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording.model_file import format_model
from cofuse.shared.scenarios import load_scenario
from cofuse.shared.service import now_ns
from cofuse.shared.simulate import Simulation, simulate
from cofuse.shared.site import Formation, load_site

from .conftest import (
    SITE_FILE,
    Collector,
    Publisher,
    poll,
    stops_cleanly,
    wait_alive,
    wait_health,
)

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
FORMATION = SITE.formation_by_name["cart1"]
RN_NAMES = [rn.name for rn in SITE.reference_nodes]
PERIOD_S = 0.1
WARM_UP_S = 3.0  # issue 4 scores the error after the first 3 s


def write_model(path: Path, model=PAPER_LOG) -> Path:
    """A model file (the format `cofuse calibrate` keeps and `cofuse fuse --model` reads)."""
    path.write_text(format_model(PathLossModelMsg(
        t_ns=1, kind="log", A=model.A, n=model.n, sigma=model.sigma, n_samples=1000,
        residual_sigma=model.sigma, fitted_at_ns=1)) + "\n")
    return path


@dataclass
class SimulatedFeed:
    """A formation of the demo site (cart1 unless said) walking paper-2d, as the RSS batches and
    attitude samples that `cofuse ingest` and `cofuse attitude` would publish, stamped from
    `t0_ns`."""

    simulation: Simulation
    t0_ns: int
    formation: Formation = FORMATION

    @classmethod
    def walk(cls, seconds: float, seed: int = 7, formation: Formation = FORMATION
             ) -> SimulatedFeed:
        scenario = site_scenario(load_scenario("paper-2d"), SITE, formation)
        simulation = simulate(scenario, truth=PAPER_LOG, period=PERIOD_S, runs=1,
                              rng=np.random.default_rng(seed), nodes=len(formation.nodes),
                              duration=seconds)
        return cls(simulation, now_ns(), formation)

    @property
    def rounds(self) -> int:
        return len(self.simulation.t)

    def t_ns(self, k: int) -> int:
        return self.t0_ns + round(self.simulation.t[k] * 1e9)

    def messages(self, k: int) -> list[tuple[str, bytes]]:
        """(key, payload) of round k: each node's attitude, then each node's RSS batch."""
        t_ns, N, formation = self.t_ns(k), len(RN_NAMES), self.formation
        roll, pitch, yaw = self.simulation.attitude[k].tolist()
        out = [(keys.attitude(SITE.site, formation.name, node),
                encode(AttitudeSample(t_ns=t_ns, formation=formation.name, node=node, roll=roll,
                                      pitch=pitch, yaw=yaw)))
               for node in formation.nodes]
        for i, node in enumerate(formation.nodes):
            rss = self.simulation.rss[0, k, i * N:(i + 1) * N]
            heard = np.isfinite(rss)
            out.append((keys.rss(SITE.site, formation.name, "gw0"),
                        encode(RssBatch(t_ns=t_ns, gateway="gw0", formation=formation.name,
                                        node=node, beacon_seq=k,
                                        rn=[n for n, h in zip(RN_NAMES, heard) if h],
                                        rss_dbm=rss[heard].tolist()))))
        return out

    def errors(self, estimates: list[Estimate]) -> np.ndarray:
        """Host position error of each estimate after the warm-up, by its round's time."""
        index = {self.t_ns(k): k for k in range(self.rounds)}
        D = SITE.dim
        return np.array([np.linalg.norm(np.subtract(e.position,
                                                    self.simulation.truth_states[index[e.t_ns], :D]))
                         for e in estimates if self.simulation.t[index[e.t_ns]] >= WARM_UP_S])


class PacedPublisher(Publisher):
    """A `Publisher` that can keep a feed at a steady rate."""

    def __init__(self, session: zenoh.Session) -> None:
        super().__init__(session)
        self._next = time.monotonic()

    def pace(self, seconds: float) -> None:
        """Return `seconds` after the previous call (keeps a feed at a steady rate)."""
        self._next = max(self._next + seconds, time.monotonic())
        while time.monotonic() < self._next:
            time.sleep(max(0.0, self._next - time.monotonic()))


def start_fuser(launch, router, model_file: Path, *extra: str):
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE,
                   "--model", model_file, "--formation", FORMATION.name, "--health-period", "0.2",
                   *extra)
    return fuser


def test_fuser_tracks_a_simulated_formation_and_shrugs_off_malformed_payloads(
        launch, router, session, tmp_path):
    fuser = start_fuser(launch, router, write_model(tmp_path / "model.json"))
    estimates = Collector(session, keys.estimate(SITE.site, FORMATION.name), Estimate)
    assert wait_alive(session, keys.alive(SITE.site, "fuse", "main")), fuser.output()
    # Its subscriptions follow its token within milliseconds; the filter modules take longer.
    assert wait_health(session, SITE.site, "fuse", "main", lambda c: True, timeout=60)

    feed = SimulatedFeed.walk(seconds=12.0)
    publisher = PacedPublisher(session)
    rss_key = keys.rss(SITE.site, FORMATION.name, "gw0")
    good = msgspec.msgpack.decode(feed.messages(0)[-1][1])
    malformed = [b"\xc1 not msgpack", b"",
                 msgspec.msgpack.encode(dict(good, rss_dbm=[float("nan")] * len(good["rn"]))),
                 msgspec.msgpack.encode(dict(good, rn=good["rn"][:1])),
                 msgspec.msgpack.encode({"schema": 1, "t_ns": 5})]
    for k in range(feed.rounds):
        for key, payload in feed.messages(k):
            publisher.put(key, payload)
        if k % 20 == 10:
            publisher.put(rss_key, malformed[(k // 20) % len(malformed)])
        # At 10 Hz, as the hardware sends them. Zenoh hands each subscription's samples to the
        # fuser on its own thread, and on a loaded machine one thread can lag another by a tenth
        # of a second: at 10 Hz that is within the 0.5 s an attitude may be from its round (a
        # feed 10 times faster had them stale); nor does the feed run ahead of the fuser's clock
        # (readings stamped more than 2 s ahead of it are dropped).
        publisher.pace(PERIOD_S)
    sent_malformed = sum(1 for k in range(feed.rounds) if k % 20 == 10)

    got = estimates.wait_for(lambda m: len(m) == feed.rounds, timeout=60)
    assert got, f"{len(estimates.snapshot())} of {feed.rounds} estimates\n{fuser.output()}"
    health = wait_health(session, SITE.site, "fuse", "main",
                         lambda c: c.get("malformed") == sent_malformed, timeout=30)
    assert health is not None, fuser.output()
    counters = health.counters
    errors = feed.errors(estimates.snapshot())
    print(f"\nfuser: {feed.rounds} rounds -> {len(estimates.snapshot())} estimates; host error "
          f"after {WARM_UP_S} s: mean {errors.mean():.3f} m, max {errors.max():.3f} m; "
          f"counters {counters}")
    assert errors.mean() < 0.5
    assert not any(e.attitude_stale for e in estimates.snapshot())
    assert counters["dropped_late"] == 0 and counters["no_model_yet"] == 0

    stops_cleanly(fuser)


def test_fuser_without_a_model_keeps_the_batches_for_it_and_stops_on_sigterm(launch, router,
                                                                            session):
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE,
                   "--health-period", "0.2")
    assert wait_alive(session, keys.alive(SITE.site, "fuse", "main")), fuser.output()
    feed = SimulatedFeed.walk(seconds=1.0)
    publisher = PacedPublisher(session)

    def fed_and_counted() -> bool:
        for key, payload in feed.messages(0):
            publisher.put(key, payload)
        return wait_health(session, SITE.site, "fuse", "main",
                           lambda c: c.get("waiting_for_model", 0) >= 2,
                           timeout=0.5) is not None

    assert poll(fed_and_counted, timeout=30), fuser.output()
    stops_cleanly(fuser)


def position_variance(estimate: Estimate) -> float:
    """The trace of the position block of the estimate's covariance, m²."""
    S, D = estimate.covariance_dim, len(estimate.position)
    return float(np.trace(np.reshape(estimate.covariance, (S, S))[:D, :D]))


def test_a_fuser_killed_and_started_again_continues_its_track_from_the_routers_last_estimate(
        launch, router, session, tmp_path):
    """Issue 9's acceptance: a fuser killed with SIGKILL and started again resumes its
    formation from the last estimate (which the router keeps, services/router/cache.py): its
    first estimate says `resumed`, lies within 0.5 m of the last one before the kill and is as
    certain, where a fresh track would start from a multilateration fix (variance about 1.5 m²,
    error up to 1 m). The formation stands still while its fuser is down (the feed pauses and
    goes on with the next round), so the 0.5 m is the track's continuity, not the walk."""
    model = write_model(tmp_path / "model.json")
    estimates = Collector(session, keys.estimate(SITE.site, FORMATION.name), Estimate)
    feed = SimulatedFeed.walk(seconds=12.0)
    publisher = PacedPublisher(session)

    def ready_fuser():
        fuser = start_fuser(launch, router, model)
        # Its shard token is declared once it has resumed what the router keeps and can fuse.
        assert wait_alive(session, keys.shard(SITE.site, "fuse", "main"), 30), fuser.output()
        return fuser

    def send(rounds: range) -> None:
        for k in rounds:
            for key, payload in feed.messages(k):
                publisher.put(key, payload)
            publisher.pace(PERIOD_S)  # at 10 Hz, as the hardware sends them (the test above)

    killed = ready_fuser()
    half = feed.rounds // 2
    send(range(half))
    last_ns = feed.t_ns(half - 1)
    got = estimates.wait_for(lambda m: [e for e in m if e.t_ns == last_ns], 20)
    assert got, f"no estimate of round {half - 1}\n{killed.output()}"
    [last] = got
    cached = [decode(Estimate, reply.ok.payload)
              for reply in session.get(keys.estimate(SITE.site, FORMATION.name), timeout=2.0)
              if reply.ok is not None]
    assert [e.t_ns for e in cached] == [last_ns], "the router does not hold the last estimate"

    killed.process.send_signal(signal.SIGKILL)
    assert killed.wait(10) == -signal.SIGKILL
    restarted = ready_fuser()
    send(range(half, feed.rounds))
    after = estimates.wait_for(lambda m: len([e for e in m if e.t_ns > last_ns])
                               >= feed.rounds - half, 60)  # a deadline, not a speed bound
    assert after, f"{len(estimates.snapshot())} estimates of {feed.rounds}\n{restarted.output()}"
    resumed = sorted((e for e in estimates.snapshot() if e.t_ns > last_ns), key=lambda e: e.t_ns)
    first = resumed[0]
    jump = float(np.linalg.norm(np.subtract(first.position, last.position)))
    errors = feed.errors(resumed)
    print(f"\nfirst estimate after the restart: {first.track_start!r}, {jump:.3f} m from the last "
          f"before the kill; position variance {position_variance(last):.4f} -> "
          f"{position_variance(first):.4f} m²; error after the restart mean {errors.mean():.3f} m, "
          f"max {errors.max():.3f} m")
    assert first.t_ns == feed.t_ns(half) and first.track_start == "resumed", first
    assert jump < 0.5
    assert position_variance(first) <= 2 * position_variance(last)
    assert not any(e.track_start for e in resumed[1:])
    assert errors.mean() < 0.5
    assert wait_health(session, SITE.site, "fuse", "main", lambda c: c.get("resumed") == 1, 10)
