"""`cofuse calibrate` and `cofuse fuse` as real processes: a fuser started 10 s after the
calibration service has its model within 1 s; a calibration service restarted without new
samples publishes the model it had."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from cofuse.services.calibrate.cli import INBOX_CAPACITY
from cofuse.shared import keys
from cofuse.shared.inbox import DEFAULT_MAX_BYTES
from cofuse.shared.messages import (
    CalibrationSamples,
    Health,
    MessageError,
    PathLossModelMsg,
    decode,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.recording.model_file import load_model
from cofuse.shared.site import load_site

from .conftest import SITE_FILE, Collector, Stopwatch, poll, stops_cleanly, wait_alive

pytestmark = pytest.mark.integration

SITE = load_site(SITE_FILE)
MODEL_KEY = keys.calibration_model(SITE.site)
LATE_JOIN_S = 10.0  # issue 4: "a fuser started 10 s after the calibration service"
MODEL_WITHIN_S = 1.0


def report(rng: np.random.Generator, receiver: int, seq: int) -> bytes:
    """RN `receiver` reporting every other RN's beacon, drawn from the paper's log model."""
    rns = SITE.reference_nodes
    others = [rn for k, rn in enumerate(rns) if k != receiver]
    d = [float(np.linalg.norm(np.subtract(rn.position, rns[receiver].position))) for rn in others]
    rss = PAPER_LOG.mean_rss(np.array(d)) + rng.normal(0.0, PAPER_LOG.sigma, len(d))
    return encode(CalibrationSamples(t_ns=time.time_ns(), gateway="gw0", beacon_seq=seq,
                                     tx=[rn.name for rn in others],
                                     rx=[rns[receiver].name] * len(others), distance_m=d,
                                     rss_dbm=np.clip(rss, -119.0, -1.0).tolist()))


def start_calibration(launch, router, state):
    return launch("calibrate", "--connect", router.endpoint, "--site-config", SITE_FILE,
                  "--state", state, "--min-samples", "150", "--health-period", "0.2")


def feed_until_fitted(session, models: Collector, timeout: float = 60.0) -> PathLossModelMsg:
    """Publish RN↔RN reports until the service publishes a model; that model."""
    publisher = session.declare_publisher(keys.calibration_samples(SITE.site, "gw0"))
    rng = np.random.default_rng(11)
    seq = iter(range(1 << 30))

    def fitted():
        k = next(seq)
        publisher.put(report(rng, k % len(SITE.reference_nodes), k))
        return models.snapshot()[-1] if models.snapshot() else None

    model = poll(fitted, timeout)
    publisher.undeclare()
    assert model is not None, "the calibration service published no model"
    return model


def same_fit(a: PathLossModelMsg, b: PathLossModelMsg) -> bool:
    """Equal but for the publication time."""
    return (a.fitted_at_ns, a.valid_from_ns, a.A, a.n, a.sigma, a.rx_offsets, a.n_samples) == \
        (b.fitted_at_ns, b.valid_from_ns, b.A, b.n, b.sigma, b.rx_offsets, b.n_samples)


def test_a_fuser_started_10_s_after_calibration_has_the_model_within_1_s(
        launch, router, session, tmp_path):
    calibration_started = time.monotonic()
    calibration = start_calibration(launch, router, tmp_path / "state.json")
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), calibration.output()
    published = feed_until_fitted(session, models)
    fitted_after = time.monotonic() - calibration_started
    # The scenario itself: the fuser joins LATE_JOIN_S after the calibration service started.
    time.sleep(max(0.0, calibration_started + LATE_JOIN_S - time.monotonic()))

    health = Collector(session, keys.health(SITE.site, "fuse", "main"), Health)
    published_before = models.snapshot()
    fuser_started = time.monotonic()
    latency = Stopwatch(since=fuser_started)
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE,
                   "--health-period", "5")
    has_model = health.wait_for(
        lambda messages: any(m.counters.get("models", 0) >= 1 for m in messages), timeout=60)
    latency.stop()
    assert has_model, fuser.output()
    # It asked for the model: the calibration service has published none since.
    assert models.snapshot() == published_before
    # The fuser's own log: when it joined the network and when it took the model.
    log = fuser.output()
    stamps = {name: re.search(rf"(\d\d):(\d\d):(\d\d),(\d{{3}}) \S+ INFO {pattern}", log)
              for name, pattern in (("joined", r"fuse/main joined"), ("model", r"using the"))}
    joined_to_model = float("nan")
    if all(stamps.values()):
        seconds = {name: int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3]) + int(m[4]) / 1000
                   for name, m in stamps.items()}
        joined_to_model = seconds["model"] - seconds["joined"]
    print(f"\nmodel fitted {fitted_after:.2f} s after the calibration service started; fuser "
          f"started {fuser_started - calibration_started:.2f} s after it; model in the fuser "
          f"{latency} after its start ({joined_to_model:.3f} s after it joined)")
    assert latency.within(MODEL_WITHIN_S), str(latency)
    assert f"A={published.A:.2f} dBm n={published.n:.3f}" in log
    stops_cleanly(fuser)


def test_a_restarted_calibration_service_publishes_the_model_it_had(
        launch, router, session, tmp_path):
    state = tmp_path / "state.json"
    first = start_calibration(launch, router, state)
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main")), first.output()
    had = feed_until_fitted(session, models)
    assert had.A == pytest.approx(PAPER_LOG.A, abs=2.0)
    assert had.n == pytest.approx(PAPER_LOG.n, abs=0.3)
    assert had.valid_from_ns == had.fitted_at_ns + 1_000_000_000  # applies after the --lead
    stops_cleanly(first)
    # The newest fit is the one on disk, in the model-file format.
    assert poll(lambda: state.exists() and same_fit(load_model(state), models.snapshot()[-1]), 10)
    kept = models.snapshot()[-1]

    after_restart = Collector(session, MODEL_KEY, PathLossModelMsg)
    second = start_calibration(launch, router, state)
    assert after_restart.wait_for(lambda m: m, timeout=60), second.output()
    assert same_fit(after_restart.snapshot()[0], kept)

    # And a late joiner's query gets it too, from any Zenoh client.
    def queried():
        replies = [r.ok for r in session.get(MODEL_KEY, timeout=1.0) if r.ok is not None]
        try:
            return [decode(PathLossModelMsg, sample.payload) for sample in replies]
        except MessageError:
            return None

    answers = poll(queried, timeout=30)
    assert answers and same_fit(answers[0], kept)
    stops_cleanly(second)
    assert "publishing the model saved in" in second.output()


def test_calibration_health_carries_its_inbox_gauges(launch, router, session, tmp_path):
    """Every service's Health shows its inbox: depth, bytes, the age of the oldest message and
    its limits (docs/wire.md, Health gauges); here after the service has taken its readings."""
    health = Collector(session, keys.health(SITE.site, "calibrate", "main"), Health)
    models = Collector(session, MODEL_KEY, PathLossModelMsg)
    start_calibration(launch, router, tmp_path / "state.json")
    assert wait_alive(session, keys.alive(SITE.site, "calibrate", "main"))
    feed_until_fitted(session, models)
    settled = health.wait_for(lambda messages: next(
        (m for m in messages if m.counters.get("calibration_reports", 0) > 0
         and m.gauges.get("inbox_depth") == 0.0), None), 10.0)
    assert settled is not None, "no Health with the inbox emptied after the readings"
    gauges = settled.gauges
    assert gauges["inbox_capacity"] == INBOX_CAPACITY
    assert gauges["inbox_max_bytes"] == DEFAULT_MAX_BYTES
    assert gauges["inbox_bytes"] == 0.0 and gauges["inbox_oldest_age_s"] == 0.0
    assert gauges["inbox_max_wait_s"] >= 0.0
