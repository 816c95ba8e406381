"""Issue 9's defects 1, 2 and 7 against real processes: `cofuse fuse` on a real router, fed a
simulated formation's valid 10 Hz traffic by this test, with one hostile message (or twenty) in
the middle. Each test asserts the claim of the issue's acceptance — no single message stops a
formation's estimates for longer than one round timeout — in message time: the gap between two
consecutive estimates' round times (`t_ns`) on a formation's key is at most the fuser's
`epoch_timeout`, so at most one round of ten per second may be missing, and the last round of
the feed is estimated. Orderings are asserted per key only (Zenoh orders per key), and no bound is
on wall-clock time: every wait polls with a deadline.

1. One RssBatch with the next `beacon_seq` and `t_ns` ten years ahead, and one AttitudeSample ten
   years ahead: both dropped as `ahead_of_clock` (services/fuse/fusion.Fuser._plausible) and the
   formation goes on (it used to give no estimate for the rest of the run). One batch stamped
   1.5 s ahead, within the clock tolerance: the round it opens is dropped or its update undone
   (`rolled_back`), and the genuine rounds go on (they used to be dropped for 1.5 s).
2. One batch with `beacon_seq` + 30000, and the formation's counter restarting from 5100 to 0
   (its nodes rebooted): each starts a new round at once (shared/tracking/rounds.SequenceRounds,
   `sequence_restarts`), and the formation goes on (it used to freeze for the rest of the run,
   and for 510 s after a reboot). One node of the formation rebooting alone (its counter
   5100 -> 0, the other's going on): each node's counter is mapped to the formation's rounds
   through its own offset, re-anchored by time, so both nodes' readings stay in every round
   (they used to be fused with one node for the rest of the run).
7. Twenty well-formed 14 MB RssBatch payloads on one formation's RSS key, and twenty of 200 KiB:
   the 14 MB ones dropped by Zenoh's transport while they arrive (its rx `max_message_size`,
   1 MiB in cofuse's safe defaults), the 200 KiB ones dropped as `oversized` by the fuser before
   they are copied or decoded (services/fuse/cli.py), the fuser's resident
   memory stays within 50 MB of what it was before them (it went from 116 to 350 MB), and both
   formations keep their estimates. The router's cache of the last estimates, which a resuming
   fuser reads, keeps no oversized payload either.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import msgspec
import psutil
import pytest
from cofuse.shared import keys
from cofuse.shared.messages import AttitudeSample, Estimate, RssBatch, decode, encode
from cofuse.shared.service import now_ns
from cofuse.shared.tracking.settings import TrackingSettings

from .conftest import SITE_FILE, Collector, Publisher, poll, wait_alive, wait_health
from .test_fuse import (
    FORMATION,
    PERIOD_S,
    SITE,
    PacedPublisher,
    SimulatedFeed,
    start_fuser,
    write_model,
)

pytestmark = pytest.mark.integration

EPOCH_TIMEOUT_NS = round(TrackingSettings().epoch_timeout * 1e9)
"""The fuser's round timeout (its default --epoch-timeout), the longest gap allowed."""
TEN_YEARS_NS = 10 * 365 * 24 * 3600 * 10**9
FEED_S = 8.0
HOSTILE_ROUND = 30
"""Rounds before the hostile message: the track has started and settled by then."""
DEADLINE_S = 60.0


Messages = list[tuple[str, bytes]]


def rss_of(messages: Messages) -> list[tuple[str, RssBatch]]:
    return [(key, decode(RssBatch, payload)) for key, payload in messages if "/rss/" in key]


def with_seq(messages: Messages, seq: int) -> Messages:
    """The round's messages with every RSS batch carrying `seq` (a node's u16 counter)."""
    out = []
    for key, payload in messages:
        if "/rss/" in key:
            payload = encode(msgspec.structs.replace(decode(RssBatch, payload), beacon_seq=seq))
        out.append((key, payload))
    return out


def feed_at_10_hz(session, feeds: list[SimulatedFeed],
                  extra: Callable[[int], Messages] = lambda k: [],
                  seq: Callable[[int], int] = lambda k: k) -> None:
    """Publish every round of `feeds` at 10 Hz, each round's batches with beacon_seq `seq(k)`,
    then `extra(k)` (the hostile messages)."""
    publisher = PacedPublisher(session)
    for k in range(min(feed.rounds for feed in feeds)):
        messages = [m for feed in feeds for m in with_seq(feed.messages(k), seq(k))]
        for key, payload in messages + extra(k):
            publisher.put(key, payload)
        publisher.pace(PERIOD_S)


def ready(session, fuser) -> None:
    """The fuser has resumed nothing, joined its shard and loaded the filter (its first Health
    comes after its subscriptions)."""
    assert wait_alive(session, keys.shard(SITE.site, "fuse", "main"), DEADLINE_S), \
        fuser.output()
    assert wait_health(session, SITE.site, "fuse", "main", lambda c: True, DEADLINE_S), \
        fuser.output()


def fusing_cart1(launch, router, session, tmp_path) -> tuple[object, Collector, SimulatedFeed]:
    """A ready fuser of cart1 with a pinned model, a collector of its estimates, and the feed
    for it."""
    fuser = start_fuser(launch, router, write_model(tmp_path / "model.json"))
    estimates = Collector(session, keys.estimate(SITE.site, FORMATION.name), Estimate)
    ready(session, fuser)
    return fuser, estimates, SimulatedFeed.walk(FEED_S)


def assert_estimates_continue(collector: Collector, feed: SimulatedFeed, fuser,
                              forged_ns: int | None = None) -> list[Estimate]:
    """Every estimate of the formation arrived in round order, the last round's among them,
    and no two consecutive ones are further apart in message time than one round timeout;
    `forged_ns`: the time of a forged round, whose estimate, if one was published, is left out."""
    last_ns = feed.t_ns(feed.rounds - 1)
    got = collector.wait_for(lambda m: any(e.t_ns == last_ns for e in m), DEADLINE_S)
    estimates = [e for e in collector.snapshot() if e.t_ns != forged_ns]
    times = [e.t_ns for e in estimates]
    assert got, (f"{feed.formation.name}: no estimate of the last round; {len(times)} of "
                 f"{feed.rounds}, the last at round "
                 f"{(times[-1] - feed.t0_ns) / (PERIOD_S * 1e9) if times else None}\n"
                 f"{fuser.output()[-3000:]}")
    assert times == sorted(times), f"{feed.formation.name}: estimates out of round order on " \
                                   "their key"
    gaps = [b - a for a, b in zip(times, times[1:])]
    longest = max(gaps)
    print(f"\n{feed.formation.name}: {len(times)} estimates of {feed.rounds} rounds, longest gap "
          f"{longest / 1e9:.2f} s of message time")
    assert times[0] <= feed.t_ns(HOSTILE_ROUND - 1), "the track had not started before"
    assert longest <= EPOCH_TIMEOUT_NS, (
        f"{feed.formation.name}: a gap of {longest / 1e9:.2f} s of message time, after round "
        f"{(times[gaps.index(longest)] - feed.t0_ns) / (PERIOD_S * 1e9):.0f}")
    assert all(feed.t0_ns <= t <= last_ns for t in times)
    return estimates


def test_one_reading_and_one_attitude_ten_years_ahead_stop_nothing(launch, router, session,
                                                                    tmp_path):
    fuser, estimates, feed = fusing_cart1(launch, router, session, tmp_path)

    def hostile(k: int) -> Messages:
        if k == HOSTILE_ROUND:  # the next round's batch of the host, ten years ahead
            key, batch = rss_of(feed.messages(k + 1))[0]
            return [(key, encode(msgspec.structs.replace(batch, t_ns=batch.t_ns + TEN_YEARS_NS)))]
        if k == HOSTILE_ROUND + 10:  # one node's attitude, ten years ahead
            node = FORMATION.nodes[1]
            return [(keys.attitude(SITE.site, FORMATION.name, node),
                     encode(AttitudeSample(t_ns=feed.t_ns(k) + TEN_YEARS_NS,
                                           formation=FORMATION.name, node=node, roll=0.0,
                                           pitch=0.0, yaw=0.0)))]
        return []

    feed_at_10_hz(session, [feed], hostile)
    got = assert_estimates_continue(estimates, feed, fuser)
    # The attitude wait still works: a future attitude sample used to end it for good.
    assert not any(e.attitude_stale for e in got)
    health = wait_health(session, SITE.site, "fuse", "main",
                         lambda c: c.get("ahead_of_clock", 0) >= 2, timeout=DEADLINE_S)
    assert health is not None, fuser.output()
    assert health.counters["ahead_of_clock"] == 2


AHEAD_NS = 1_550_000_000
"""Within the fuser's clock tolerance (READING_MAX_AHEAD_NS, 2 s), and between two rounds' times."""


def test_one_reading_stamped_a_second_and_a_half_ahead_stops_nothing(launch, router, session,
                                                                     tmp_path):
    # It used to move the formation's track to its time: every genuine round for 1.5 s was
    # dropped as older than the track (`dropped_late`).
    fuser, estimates, feed = fusing_cart1(launch, router, session, tmp_path)
    key, batch = rss_of(feed.messages(HOSTILE_ROUND + 1))[1]  # the next round's second batch
    forged_ns = batch.t_ns + AHEAD_NS
    forged = encode(msgspec.structs.replace(batch, t_ns=forged_ns))
    feed_at_10_hz(session, [feed], lambda k: [(key, forged)] if k == HOSTILE_ROUND else [])
    got = assert_estimates_continue(estimates, feed, fuser, forged_ns)
    # Only the round the forgery came in may differ (readings missing, or its own mixed in):
    # every other estimate is of a round's time with all of that round's readings.
    sent = {feed.t_ns(k): sum(len(b.rn) for _, b in rss_of(feed.messages(k)))
            for k in range(feed.rounds)}
    touched = [e for e in got if e.readings_used + e.readings_rejected != sent.get(e.t_ns)]
    assert len(touched) <= 1, touched
    health = wait_health(session, SITE.site, "fuse", "main",
                         lambda c: c.get("late_readings", 0) >= len(batch.rn), timeout=DEADLINE_S)
    assert health is not None, fuser.output()
    assert health.counters.get("dropped_late", 0) == 0


REBOOT_ROUND = 50
BEFORE_REBOOT = 5100


def counter_of_rebooting_nodes(k: int) -> int:
    """The nodes' beacon counter: 5100 at the round before REBOOT_ROUND, then 0, 1, ..."""
    return BEFORE_REBOOT - (REBOOT_ROUND - 1) + k if k < REBOOT_ROUND else k - REBOOT_ROUND


def test_a_sequence_jump_and_a_node_reboot_start_new_rounds_at_once(launch, router, session,
                                                                    tmp_path):
    fuser, estimates, feed = fusing_cart1(launch, router, session, tmp_path)

    def jump(k: int) -> Messages:
        if k != HOSTILE_ROUND:
            return []
        key, batch = rss_of(feed.messages(k))[0]  # the host's batch again, seq + 30000
        seq = (counter_of_rebooting_nodes(k) + 30000) % 65536
        return [(key, encode(msgspec.structs.replace(batch, beacon_seq=seq)))]

    feed_at_10_hz(session, [feed], jump, seq=counter_of_rebooting_nodes)
    assert_estimates_continue(estimates, feed, fuser)
    # Rounds started because the counter went back while time went on: after the jump, and at
    # the reboot.
    health = wait_health(session, SITE.site, "fuse", "main",
                         lambda c: c.get("sequence_restarts", 0) >= 2, timeout=DEADLINE_S)
    assert health is not None, fuser.output()


def test_one_node_rebooting_in_its_formation_keeps_its_readings_in_the_rounds(
        launch, router, session, tmp_path):
    fuser, estimates, feed = fusing_cart1(launch, router, session, tmp_path)
    host, rebooted = FORMATION.nodes
    host_key = keys.rss(SITE.site, FORMATION.name, "gw0")

    def round_with_one_node_rebooted(k: int) -> Messages:
        """The round again, its second node's counter restarted at REBOOT_ROUND, the host's not
        (the feed itself is sent with no RSS: see below)."""
        out = []
        for key, batch in rss_of(feed.messages(k)):
            seq = (BEFORE_REBOOT - (REBOOT_ROUND - 1) + k if batch.node == host
                   else counter_of_rebooting_nodes(k))
            out.append((key, encode(msgspec.structs.replace(batch, beacon_seq=seq))))
        return out

    publisher = PacedPublisher(session)
    for k in range(feed.rounds):
        for key, payload in feed.messages(k):
            if "/rss/" not in key:
                publisher.put(key, payload)
        for key, payload in round_with_one_node_rebooted(k):
            assert key == host_key
            publisher.put(key, payload)
        publisher.pace(PERIOD_S)
    got = assert_estimates_continue(estimates, feed, fuser)
    # Both nodes' readings in every round after the reboot, as before it.
    after = [e for e in got if e.t_ns >= feed.t_ns(REBOOT_ROUND)]
    before = [e for e in got if feed.t_ns(HOSTILE_ROUND) <= e.t_ns < feed.t_ns(REBOOT_ROUND)]
    mean = lambda es: sum(e.readings_used + e.readings_rejected for e in es) / len(es)  # noqa: E731
    print(f"readings per estimate: {mean(before):.1f} before the reboot, {mean(after):.1f} after")
    assert mean(after) >= 0.8 * mean(before)


HUGE_BYTES = 14 * 1024 * 1024
HUGE_COUNT = 20
MEMORY_SLACK = 50 * 1024 * 1024


LARGE_BYTES = 200 * 1024
"""Over the fuser's payload limit (64 KiB), under the transport's (MAX_MESSAGE_BYTES, 1 MiB)."""


def huge_batch(template: RssBatch, size: int = HUGE_BYTES) -> bytes:
    """A well-formed RssBatch of about `size` bytes (14 MB: a million readings of one RN)."""
    readings = size // 14  # "rn01" (5 bytes) and a float64 (9 bytes) per reading
    payload = encode(msgspec.structs.replace(template, rn=[template.rn[0]] * readings,
                                             rss_dbm=[template.rss_dbm[0]] * readings))
    assert len(payload) >= size - 1024
    decode(RssBatch, payload)  # well-formed: it would decode
    return payload


class PeakMemory:
    """The largest resident set size of a process, sampled every 20 ms on a thread."""

    def __init__(self, pid: int) -> None:
        self.process = psutil.Process(pid)
        self.peak = self.process.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, self.process.memory_info().rss)

    def stop(self) -> int:
        """The peak so far; call it while the process runs (a test that failed before may not,
        and its sampling then ends with the process)."""
        self._stop.set()
        self._thread.join()
        return max(self.peak, self.process.memory_info().rss)


def test_twenty_14_mb_batches_are_dropped_before_decoding_in_bounded_memory(
        launch, router, session, tmp_path):
    cart2 = SITE.formation_by_name["cart2"]
    fuser = launch("fuse", "--connect", router.endpoint, "--site-config", SITE_FILE,
                   "--model", write_model(tmp_path / "model.json"), "--formation", FORMATION.name,
                   "--formation", cart2.name, "--health-period", "0.2")
    collectors = {f.name: Collector(session, keys.estimate(SITE.site, f.name), Estimate)
                  for f in (FORMATION, cart2)}
    ready(session, fuser)
    feeds = [SimulatedFeed.walk(FEED_S), SimulatedFeed.walk(FEED_S, seed=8, formation=cart2)]
    [(rss_key, template)] = rss_of(feeds[0].messages(0))[:1]
    huge, large = huge_batch(template), huge_batch(template, LARGE_BYTES)
    sent = {"huge": 0}
    memory: dict[str, object] = {}

    def flood(k: int) -> Messages:
        if k == HOSTILE_ROUND - 1:  # the fuser has fused both formations for 2.9 s
            memory["before"] = psutil.Process(fuser.pid).memory_info().rss
            memory["peak"] = PeakMemory(fuser.pid)
        if HOSTILE_ROUND <= k < HOSTILE_ROUND + HUGE_COUNT and k % 2 == 0:
            sent["huge"] += 2
            return [(rss_key, huge), (rss_key, large), (rss_key, huge), (rss_key, large)]
        return []

    feed_at_10_hz(session, feeds, flood)
    try:
        for feed in feeds:
            assert_estimates_continue(collectors[feed.formation.name], feed, fuser)
        health = wait_health(session, SITE.site, "fuse", "main",
                             lambda c: c.get("oversized", 0) >= HUGE_COUNT, timeout=DEADLINE_S)
    finally:
        peak = memory["peak"].stop()
        before = memory["before"]
        print(f"fuser resident memory: {before / 2**20:.0f} MB before {sent['huge']} payloads "
              f"of {len(huge) / 2**20:.1f} MB, at most {peak / 2**20:.0f} MB after them")
    assert sent["huge"] == HUGE_COUNT
    assert health is not None, fuser.output()
    c = health.counters
    # Every 200 KiB one reaches the fuser and is counted; a 14 MB one is dropped either by the
    # Zenoh transport on the way (its rx max_message_size, 1 MiB in cofuse's defaults,
    # shared/zenoh_config.MAX_MESSAGE_BYTES), which counts nothing, or, when it got through
    # whole, by the fuser, counted (11 of 20 did in one run).
    assert HUGE_COUNT <= c["oversized"] <= 2 * HUGE_COUNT
    # Dropped before decoding: not one of them counted as a batch, malformed or dropped later.
    assert c.get("malformed", 0) == 0 and c.get("oversized_input", 0) == 0
    assert c["batches"] == sum(2 * feed.rounds for feed in feeds)
    assert peak - before <= MEMORY_SLACK


def test_the_routers_estimate_cache_keeps_no_oversized_payload(router, session):
    """What a resuming fuser reads (the router's last estimate per formation, services/router/
    cache.py) is bounded in bytes too: a 1 MB payload on an estimate key is not kept."""
    estimate = Estimate(t_ns=now_ns(), formation="cart2", position=[1.0, 2.0],
                        velocity=[0.0, 0.0], covariance=[1.0 if i % 5 == 0 else 0.0
                                                         for i in range(16)],
                        covariance_dim=4, node=list(SITE.formation_by_name["cart2"].nodes),
                        node_position=[[1.0, 2.0], [1.5, 2.0]], readings_used=10,
                        readings_rejected=0, attitude_age_ns=0)
    publisher = Publisher(session)

    def sent_and_counted():
        # Again until the router's cache, subscribed after it began to listen, has seen both.
        publisher.put(keys.estimate(SITE.site, "cart1"), b"\x00" * 2**20)
        publisher.put(keys.estimate(SITE.site, "cart2"), encode(estimate))
        return wait_health(session, SITE.site, "router", "main",
                           lambda c: c.get("oversized", 0) >= 1
                           and c.get("cached_estimates", 0) >= 1, timeout=1.0)

    health = poll(sent_and_counted, DEADLINE_S)
    assert health is not None, router.service.output()
    assert health.counters["cached_estimates"] == 1
    cached = {str(reply.ok.key_expr): reply.ok.payload.to_bytes()
              for reply in session.get(keys.estimate(SITE.site), timeout=2.0)
              if reply.ok is not None}
    assert cached == {keys.estimate(SITE.site, "cart2"): encode(estimate)}
