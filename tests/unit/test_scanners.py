"""Receivers on their own clocks (issue: real deployments): a simulated hall of eight
independent scanners (shared/scanner_sim.py), each hearing the tag at its own rate in 1-3 Hz
with its own clock jitter, tracked by `cofuse track`'s code as a user would track a recording
written without beacon_seq."""

from __future__ import annotations

import numpy as np
import pytest
from cofuse.services.track.offline import OfflineConfig, track_recording
from cofuse.services.track.report import score
from cofuse.shared import scanner_sim
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.tracking.pipeline import DROPS
from cofuse.shared.tracking.settings import TrackingSettings
from cofuse.shared.tracking.start import MIN_ANCHORS

SEEDS = (0, 1, 2)
MAX_GAP_NS = 1_000_000_000


def track(folder):
    recording = load_recording(folder)
    run = track_recording(recording, recording.model, (), OfflineConfig(TrackingSettings(), False))
    return recording, run, score(recording, run, MAX_GAP_NS)["walker"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Per seed: the scanners' readings as written (async), the same readings with a beacon_seq
    per 0.5 s round (sequence), and the ideal coordinator's rounds (rounds)."""
    out = {}
    for seed in SEEDS:
        run = scanner_sim.simulate_scanners(seed=seed)
        base = tmp_path_factory.mktemp(f"seed{seed}")
        out[seed] = (run, {shape: track(scanner_sim.write_recording(run, base / shape, shape))
                           for shape in ("async", "sequence", "rounds")})
    return out


def mean_error(runs, shape):
    return float(np.mean([tracks[shape][2].stats["tracker"].mean for _, tracks in runs.values()]))


def test_independent_clocks_track_within_1_15_of_synchronous_rounds_and_drop_nothing(runs):
    independent, synchronous = mean_error(runs, "async"), mean_error(runs, "rounds")
    assert independent <= 1.15 * synchronous, (independent, synchronous)
    for run, tracks in runs.values():
        recording, offline, s = tracks["async"]
        assert recording.rss.beacon_seq is None
        counts = offline.formations["walker"].counts
        assert counts["readings"] == run.rss_dbm.size
        assert {reason: counts[reason] for reason in DROPS if counts[reason]} == {}
        # Windows, not one epoch per reading: most epochs hold several anchors.
        epochs = offline.formations["walker"].epochs
        assert np.median([e.anchors for e in epochs]) >= MIN_ANCHORS
        # The baselines are scored only on epochs with three or more anchors, and it is said.
        anchors = np.array([e.anchors for e in epochs])
        assert s.stats["nls"].epochs == int(np.count_nonzero(s.scored & (anchors >= MIN_ANCHORS)))
        assert s.skipped == int(np.count_nonzero(s.scored & (anchors < MIN_ANCHORS)))
        assert np.isnan(s.errors["nls"][anchors < MIN_ANCHORS]).all()
        # The filter beats a per-epoch fix on the same epochs.
        assert s.stats["tracker_anchored"].mean < s.stats["nls"].mean


def test_a_track_starts_from_a_fix_and_is_within_2_m_in_under_3_s(runs):
    for run, tracks in runs.values():
        first = int(np.argmin(run.stamp_t_ns))
        start = scanner_sim.position(scanner_sim.PATH, 0.8, np.array([0.0]))[0]
        assert np.linalg.norm(scanner_sim.ANCHORS[run.anchor[first]] - start) >= 10.0
        _, offline, s = tracks["async"]
        estimates = [e for e in offline.formations["walker"].estimates if e is not None]
        assert estimates[0].start == "first"
        within = s.t_ns[s.scored & (s.errors["tracker"] <= 2.0)]
        assert within.size and (within[0] - run.stamp_t_ns.min()) * 1e-9 < 3.0
        assert s.behaviour.converge_s < 3.0


def test_several_readings_of_a_link_per_round_are_combined_not_dropped(runs):
    for run, tracks in runs.values():
        recording, offline, _ = tracks["sequence"]
        assert recording.rss.beacon_seq is not None
        counts = offline.formations["walker"].counts
        assert counts["readings"] == run.rss_dbm.size and counts["readings_combined"] > 0
        assert {reason: counts[reason] for reason in DROPS if counts[reason]} == {}
        assert all(e.beacon_seq is not None for e in offline.formations["walker"].epochs)
    assert mean_error(runs, "sequence") <= 1.05 * mean_error(runs, "async")



def test_the_live_fuser_groups_single_readings_as_cofuse_track_does(runs):
    """Each reading published on its own, as a bridge from independent scanners does, in bursts
    as the fuser drains its inbox: the fuser (the recording's site, outline included, as its site
    file) gives back exactly the estimates of `cofuse track`."""
    from cofuse.services.fuse.fusion import Fuser
    from cofuse.services.replay import stream as replay
    from cofuse.shared.messages import encode
    from cofuse.shared.service import Counters

    _, tracks = runs[SEEDS[0]]
    recording, offline, _ = tracks["async"]
    stream = replay.build_stream(recording, recording.site.site, "bridge")
    payloads = [encode(e.message) for e in stream.events if e.kind == replay.RSS]
    site = recording.site
    assert site.outline is not None
    fuser = Fuser(site, site.formations, TrackingSettings(), stream.initial_model, Counters())
    live = []
    for start in range(0, len(payloads), 37):
        live += fuser.take([("rss", p) for p in payloads[start:start + 37]], now=0.0)
    live += fuser.flush()
    tracked = [(e.t_ns, e.position.tolist())
               for e in offline.formations["walker"].estimates if e is not None]
    assert [(e.t_ns, e.position) for e in live] == tracked and len(tracked) > 100
