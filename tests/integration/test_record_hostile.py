"""`cofuse record` as a real process on a real router, given issue 9's forged model — a
PathLossModelMsg "fitted" 100 years ahead between two genuine ones — and a 600 KiB payload: the
forgery is dropped as `implausible_model` by this host's clock (shared/clock.py), so the genuine
refit after it is still recorded, and the payload is dropped as `oversized` before it is decoded.
"""

from __future__ import annotations

import pytest
from cofuse.shared import keys
from cofuse.shared.messages import PathLossModelMsg, RssBatch, encode
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.service import now_ns

from .conftest import SITE_FILE, Publisher, stops_cleanly, wait_health
from .test_fuse import SITE

pytestmark = pytest.mark.integration

CENTURY_NS = 100 * 365 * 24 * 3600 * 10**9


def model(A: float, fitted_at_ns: int) -> PathLossModelMsg:
    return PathLossModelMsg(t_ns=now_ns(), kind="log", A=A, n=2.0, sigma=4.0, n_samples=500,
                            residual_sigma=4.0, fitted_at_ns=fitted_at_ns)


def test_the_recorder_drops_a_model_fitted_a_century_ahead_and_an_oversized_payload(
        launch, router, session, tmp_path):
    out = tmp_path / "rec"
    recorder = launch("record", "--out", out, "--connect", router.endpoint, "--site-config",
                      SITE_FILE, "--health-period", "0.2")
    # Its first Health comes once its subscriptions are made.
    assert wait_health(session, SITE.site, "record", "main", lambda c: True, 60), \
        recorder.output()
    publisher = Publisher(session)
    # A reading first (waited for: keys are not ordered with each other), so that every model
    # after it is a refit, kept in model-updates.jsonl in the order of the model key.
    publisher.put(keys.rss(SITE.site, "cart1", "gw0"), encode(RssBatch(
        t_ns=now_ns(), gateway="gw0", formation="cart1", node="mn1a", beacon_seq=1,
        rn=[SITE.reference_nodes[0].name], rss_dbm=[-50.0])))
    assert wait_health(session, SITE.site, "record", "main",
                       lambda c: c.get("rss_rows", 0) == 1, 60), recorder.output()
    model_key = keys.calibration_model(SITE.site)
    first = model(-40.0, now_ns())
    publisher.put(model_key, encode(first))
    publisher.put(model_key, encode(model(-20.0, now_ns() + CENTURY_NS)))  # the forgery
    # Over record's 64 KiB limit and under the transport's 1 MiB (a 14 MB one is dropped by
    # Zenoh on the way: shared/zenoh_config.MAX_MESSAGE_BYTES).
    publisher.put(keys.rss(SITE.site, "cart1", "gw0"), b"\x00" * (600 * 2**10))
    refit = model(-41.0, now_ns())
    publisher.put(model_key, encode(refit))
    health = wait_health(session, SITE.site, "record", "main",
                         lambda c: c.get("models_received", 0) >= 3 and c.get("oversized", 0),
                         timeout=60)
    assert health is not None, recorder.output()
    stops_cleanly(recorder, "record")

    c = health.counters
    assert (c["implausible_model"], c["models"], c["oversized"]) == (1, 2, 1), c
    assert c.get("malformed", 0) == 0 and c.get("models_not_newer", 0) == 0
    assert [m.A for m in load_recording(out).model_updates] == [first.A, refit.A]
