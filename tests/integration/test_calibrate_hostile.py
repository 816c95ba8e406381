"""Issue 9's attacks on the path-loss model and the calibration state, against real processes:
a real router, `cofuse calibrate` and `cofuse fuse` as processes, forged messages published by
the test through its own Zenoh session.

- defect 3: a model "fitted" 100 years ahead no longer hijacks the fuser;
- defect 4: forged RN↔RN readings neither take the model over nor outlive honest readings;
- defect 8: a restart keeps the readings and never replaces the model with a worse one; a
  corrupt state is moved aside instead of stopping the service; no temporary file survives;
- defect 7 (calibrate's part): an oversized payload is dropped before it is decoded.
"""

from __future__ import annotations

import itertools
import os
import signal
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil
import pytest
from cofuse.shared import keys
from cofuse.shared.messages import (
    CalibrationSamples,
    Health,
    PathLossModelMsg,
    RssBatch,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG, LogDistance
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.site import load_site

from .conftest import SITE_FILE, Collector, lossless_publisher, poll, wait_alive

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

SITE = load_site(SITE_FILE)
RNS = SITE.reference_nodes
MODEL_KEY = keys.calibration_model(SITE.site)
CENTURY_NS = 100 * 365 * 24 * 3600 * 10**9
FORGED = LogDistance(A=-20.2, n=3.97, sigma=0.15)  # what issue 9's flood made calibrate fit
REPORT_EVERY_S = 0.01  # one RN's report every 10 ms: each link at 10 Hz, like a beacon


def links() -> tuple[list[str], list[str], np.ndarray]:
    """tx, rx and length of every RN↔RN link of the site."""
    pairs = [(a, b) for b in RNS for a in RNS if a is not b]
    return ([a.name for a, _ in pairs], [b.name for _, b in pairs],
            np.array([np.linalg.norm(np.subtract(a.position, b.position)) for a, b in pairs]))


class Reports:
    """Honest RN↔RN reports, one RN at a time in turn, drawn from the paper's log model."""

    def __init__(self, session, seed: int = 11) -> None:
        self.publisher = lossless_publisher(session, keys.calibration_samples(SITE.site, "gw0"))
        self.rng = np.random.default_rng(seed)
        self.seq = itertools.count()
        self._next = time.monotonic()

    def send(self) -> None:
        k = next(self.seq)
        receiver = RNS[k % len(RNS)]
        others = [rn for rn in RNS if rn is not receiver]
        d = np.array([np.linalg.norm(np.subtract(rn.position, receiver.position)) for rn in others])
        rss = np.round(PAPER_LOG.mean_rss(d) + self.rng.normal(0.0, PAPER_LOG.sigma, d.size))
        self.publisher.put(encode(CalibrationSamples(
            t_ns=time.time_ns(), gateway="gw0", beacon_seq=k, tx=[rn.name for rn in others],
            rx=[receiver.name] * len(others), distance_m=d.tolist(),
            rss_dbm=np.clip(rss, -119.0, -1.0).tolist())))
        # Paced, so each link comes at most at the 10 Hz of a beacon.
        self._next = max(self._next + REPORT_EVERY_S, time.monotonic())
        while (pause := self._next - time.monotonic()) > 0:
            time.sleep(pause)

    def until(self, predicate, timeout: float):
        """Send reports until `predicate()` is truthy; its value, or None after `timeout`."""
        def step():
            value = predicate()
            if not value:
                self.send()
            return value
        return poll(step, timeout, interval=0.0)


def forged(copies: int, rng: np.random.Generator) -> CalibrationSamples:
    """One report with every RN link `copies` times, from FORGED, at the surveyed distances."""
    tx, rx, d = links()
    d = np.tile(d, copies)
    rss = FORGED.mean_rss(d) + rng.normal(0.0, FORGED.sigma, d.size)
    return CalibrationSamples(t_ns=time.time_ns(), gateway="gw0", beacon_seq=1, tx=tx * copies,
                              rx=rx * copies, distance_m=d.tolist(),
                              rss_dbm=np.clip(rss, -119.0, -1.0).tolist())


def honest(model: PathLossModelMsg) -> bool:
    return abs(model.A - PAPER_LOG.A) < 1.5 and abs(model.n - PAPER_LOG.n) < 0.2 \
        and model.sigma > 1.0


def start_calibration(launch, router, state: Path, *extra: str):
    return launch("calibrate", "--connect", router.endpoint, "--site-config", SITE_FILE,
                  "--state", state, "--health-period", "0.2", *extra)


def health_of(session, service: str) -> Collector:
    return Collector(session, keys.health(SITE.site, service, "main"), Health)


def latest(collector: Collector) -> dict[str, int]:
    messages = collector.snapshot()
    return messages[-1].counters if messages else {}


def stop(service) -> None:
    code, took = service.stop()
    assert code == 0, (code, str(took), service.output())


def test_a_model_fitted_a_century_ahead_does_not_hijack_the_fuser(launch, router, session,
                                                                   tmp_path):
    calibration = start_calibration(launch, router, tmp_path / "state.json",
                                    "--min-samples", "150", "--refit-every", "150")
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE,
                   "--health-period", "0.2")
    fuse_health = health_of(session, "fuse")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    for service in ("calibrate", "fuse"):
        assert wait_alive(session, keys.alive(SITE.site, service, "main")), \
            calibration.output() + fuser.output()
    reports = Reports(session)
    assert reports.until(lambda: latest(fuse_health).get("models", 0) >= 1, 30), fuser.output()

    now = time.time_ns()
    hijack = PathLossModelMsg(t_ns=now, kind="log", A=-10.0, n=2.0, sigma=3.0, n_samples=99_999,
                              residual_sigma=3.0, fitted_at_ns=now + CENTURY_NS,
                              valid_from_ns=now + CENTURY_NS)
    session.put(MODEL_KEY, encode(hijack))
    assert fuse_health.wait_for(
        lambda h: h and h[-1].counters.get("implausible_model", 0) >= 1, 30), fuser.output()

    # The genuine refits after it still reach the fuser.
    genuine = len([m for m in models.snapshot() if m.A != hijack.A])
    assert reports.until(lambda: len([m for m in models.snapshot() if m.A != hijack.A])
                         >= genuine + 1 and latest(fuse_health).get("models", 0) >= 2, 30), \
        calibration.output() + fuser.output()
    refit = [m for m in models.snapshot() if m.A != hijack.A][-1]
    log = fuser.output()
    assert f"A={refit.A:.2f} dBm n={refit.n:.3f}" in log and "A=-10.00 dBm" not in log, log
    assert "implausible_model" in log and "`fitted_at_ns` is 3.1536e+09 s ahead" in log, log
    stop(fuser)
    stop(calibration)


def test_forged_readings_neither_take_the_model_over_nor_persist(launch, router, session,
                                                                 tmp_path):
    state = tmp_path / "state.json"
    calibration = start_calibration(launch, router, state, "--min-samples", "2700",
                                    "--refit-every", "900")
    health = health_of(session, "calibrate")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), calibration.output()
    reports = Reports(session)
    # Honest readings first: 30 of each link (3 s of reports).
    assert reports.until(lambda: models.snapshot(), 60), calibration.output()
    assert honest(models.snapshot()[-1]), models.snapshot()[-1]

    rng = np.random.default_rng(5)
    forger = lossless_publisher(session, keys.calibration_samples(SITE.site, "gw0"))
    # Issue 9's flood verbatim: 36,000 readings in 10 messages (about 100 KB each); then the
    # same 36,000 readings in messages small enough to be decoded (4 copies of each link). Made
    # beforehand, so that the flood goes out as fast as this machine can send it.
    flood = [encode(forged(copies=40, rng=rng)) for _ in range(10)] \
        + [encode(forged(copies=4, rng=rng)) for _ in range(100)]
    for payload in flood:
        forger.put(payload)
    assert health.wait_for(lambda h: h and h[-1].counters.get("oversized", 0) >= 10
                           and h[-1].counters.get("duplicate_link", 0) >= 100 * 270, 60), \
        (latest(health), calibration.output())
    fitted_before = len(models.snapshot())
    # Honest readings go on: the next refits are honest, and none of them fails.
    assert reports.until(lambda: len(models.snapshot()) >= fitted_before + 2, 60), \
        calibration.output()
    counters = latest(health)
    print(f"\nafter the flood: {counters}\nmodels: "
          + "; ".join(f"A={m.A:.2f} n={m.n:.3f} sigma={m.sigma:.2f} ({m.n_samples})"
                      for m in models.snapshot()))
    assert all(honest(m) for m in models.snapshot()), models.snapshot()
    # Of the flood's 100 readings of each link, a burst's few got past the rate limit.
    assert counters.get("rate_limited", 0) >= 100 * 90 / 2, counters
    assert counters.get("fit_failed", 0) == 0
    stop(calibration)

    # What survives a restart is the honest model.
    again = Collector(session, MODEL_KEY, PathLossModelMsg)
    second = start_calibration(launch, router, state)
    assert again.wait_for(lambda m: m, 60), second.output()
    assert honest(again.snapshot()[0])
    stop(second)


def test_honest_readings_win_back_a_poisoned_model_without_a_restart(launch, router, session,
                                                                     tmp_path):
    calibration = start_calibration(launch, router, tmp_path / "state.json",
                                    "--min-samples", "100", "--refit-every", "450")
    health = health_of(session, "calibrate")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), calibration.output()
    # The worst case: the flood comes before any honest reading, so the first fit is the forger's.
    rng = np.random.default_rng(6)
    forger = lossless_publisher(session, keys.calibration_samples(SITE.site, "gw0"))
    for payload in [encode(forged(copies=4, rng=rng)) for _ in range(100)]:
        forger.put(payload)
    assert models.wait_for(lambda m: m, 60), (latest(health), calibration.output())
    poisoned = models.snapshot()[0]
    assert not honest(poisoned)
    # 30 honest readings of each link later (3 s of reports) the model is honest again.
    reports = Reports(session)
    assert reports.until(lambda: honest(models.snapshot()[-1]), 60), \
        (models.snapshot(), latest(health), calibration.output())
    recovered = models.snapshot()[-1]
    print(f"\npoisoned: A={poisoned.A:.2f} n={poisoned.n:.3f} sigma={poisoned.sigma:.2f}; "
          f"recovered after {next(reports.seq)} honest reports: A={recovered.A:.2f} "
          f"n={recovered.n:.3f} sigma={recovered.sigma:.2f} ({recovered.n_samples} readings)")
    assert latest(health).get("fit_failed", 0) == 0
    stop(calibration)


def test_a_restart_keeps_the_readings_and_the_better_model(launch, router, session, tmp_path):
    state = tmp_path / "state.json"
    first = start_calibration(launch, router, state, "--min-samples", "100",
                              "--refit-every", "500")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), first.output()
    reports = Reports(session)
    assert reports.until(lambda: [m for m in models.snapshot() if m.n_samples >= 2000], 60), \
        first.output()
    stop(first)  # saves the readings held on the way out
    kept = load_model(state)
    assert kept.n_samples >= 2000

    health = health_of(session, "calibrate")
    second = start_calibration(launch, router, state, "--min-samples", "100",
                               "--refit-every", "500")
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), second.output()
    # 200 new readings: more than --min-samples, which made the old service refit on those
    # alone (a 100-sample model replacing a 2107-sample one), fewer than --refit-every.
    assert reports.until(lambda: latest(health).get("samples", 0) >= 200, 30), second.output()
    counters = latest(health)
    assert counters["fits"] == 0, counters
    assert counters["samples_held"] >= kept.n_samples + 200, counters
    # The next refit uses the readings from before the restart as well.
    before = len(models.snapshot())
    assert reports.until(lambda: len(models.snapshot()) > before, 30), second.output()
    assert models.snapshot()[-1].n_samples >= kept.n_samples + 500
    assert "put back" in second.output() and (tmp_path / "state.samples.json").exists()
    stop(second)


@pytest.mark.parametrize("content", [b"", b'{"t_ns": 1700000000000000000, "kind": "log", "A": -4'],
                         ids=["empty", "truncated"])
def test_a_corrupt_state_is_moved_aside_and_calibrate_starts_fresh(launch, router, session,
                                                                   tmp_path, content):
    state = tmp_path / "state.json"
    state.write_bytes(content)
    calibration = start_calibration(launch, router, state, "--min-samples", "100")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), calibration.output()
    [aside] = [p for p in tmp_path.iterdir() if p.name.startswith("state.json.corrupt-")]
    assert aside.read_bytes() == content
    assert f"moved it to {aside.name}" in calibration.output()
    assert Reports(session).until(lambda: models.snapshot(), 30), calibration.output()
    assert poll(lambda: state.exists(), 30)
    assert load_model(state).kind == "log"
    stop(calibration)


def test_a_kill_mid_save_leaves_a_whole_state_and_no_temporary_file(launch, router, session,
                                                                     tmp_path):
    state = tmp_path / "state.json"
    # A refit (and a save) after every report: a SIGKILL is likely to land in a write.
    first = start_calibration(launch, router, state, "--min-samples", "100", "--refit-every", "9")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), first.output()
    reports = Reports(session)
    assert reports.until(lambda: len(models.snapshot()) >= 20, 60), first.output()
    first.process.send_signal(signal.SIGKILL)
    first.process.wait(10)
    # Whatever the kill interrupted, what is on disk is a whole model and whole readings.
    model_bytes = state.read_bytes()
    assert load_model(state).kind == "log"
    samples = tmp_path / "state.samples.json"
    samples_whole = samples.exists() and bool(msgspec.json.decode(samples.read_bytes())["links"])
    # And a stale temporary file, as a kill inside a write leaves one, is cleaned at start.
    stale = tmp_path / ".state.json.k1ll3d00.tmp"
    stale.write_bytes(model_bytes[: len(model_bytes) // 2])
    again = Collector(session, MODEL_KEY, PathLossModelMsg)
    second = start_calibration(launch, router, state)
    assert again.wait_for(lambda m: m, 60), second.output()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [], \
        sorted(os.listdir(tmp_path))
    assert f"removed {stale}" in second.output()
    assert samples_whole
    stop(second)


def test_oversized_payloads_are_dropped_before_decoding(launch, router, session, tmp_path):
    calibration = start_calibration(launch, router, tmp_path / "state.json",
                                    "--min-samples", "100")
    health = health_of(session, "calibrate")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), calibration.output()
    process = psutil.Process(calibration.pid)
    rss_before = process.memory_info().rss
    # Issue 9: 20 well-formed 14 MB batches took calibrate from 116 to 280 MB. Zenoh's transport
    # now drops a message over 1 MiB on the way (shared/zenoh_config.MAX_MESSAGE_BYTES, counted
    # nowhere); these are under it and over calibrate's own limit, which counts them.
    readings = 40_000
    huge = encode(RssBatch(t_ns=time.time_ns(), gateway="gw0", formation="cart1", node="mn1a",
                           beacon_seq=1, rn=[], rss_dbm=[], peer=["mn1b"] * readings,
                           peer_rss_dbm=[-40.0] * readings))
    assert 16 * 1024 < len(huge) < 1 << 20
    publisher = lossless_publisher(session, keys.rss(SITE.site, "cart1", "gw0"))
    peak = rss_before
    for _ in range(20):
        publisher.put(huge)
        peak = max(peak, process.memory_info().rss)
    found = health.wait_for(lambda h: h and h[-1].counters.get("oversized", 0) >= 20, 60)
    peak = max(peak, process.memory_info().rss)
    assert found, (latest(health), calibration.output())
    counters = latest(health)
    assert counters.get("malformed", 0) == 0 and counters.get("samples", 0) == 0, counters
    print(f"\n20 payloads of {len(huge) / 1e6:.1f} MB: calibrate's RSS {rss_before / 2**20:.0f} "
          f"MiB before, at most {peak / 2**20:.0f} MiB while they came")
    # And it goes on working.
    assert Reports(session).until(lambda: models.snapshot(), 30), calibration.output()
    stop(calibration)
