"""Property tests of the fuser's logic (issue 9): services/fuse/fusion.Fuser, and through it
shared/tracking/ (EpochAssembler, FormationTracker), fed genuine traffic of one formation with
hostile messages interleaved, as `cofuse fuse` feeds it (one `take` per inbox item, `release_due`
on every pass of its loop), with the receiver's clock a deterministic function of the simulated
wall time.

Genuine traffic: coordinator rounds (both nodes of cart1 report each beacon, with or without
attitude, attitude before or after the readings), or, separately, independent readings without a
beacon_seq (scanners), which the fuser groups into windows. What is claimed:

- **Dropped messages change nothing.** Any number of messages that are not valid (arbitrary
  bytes, wrong types, NaN, a batch on the attitude key...), of a formation or node this fuser
  does not run, or stamped outside the clock tolerance (more than READING_MAX_AHEAD_NS ahead,
  more than MAX_BEHIND_NS behind: far future, far past, zero), anywhere in the traffic: the
  estimates are exactly those of the genuine traffic alone, one for every round.
- **One well-formed message of the formation's own nodes, with a plausible time,** cannot stop
  its estimates for longer than a round: any beacon_seq (a jump, a wrap, a restart, none), any
  readings, any time within the tolerance (up to READING_MAX_AHEAD_NS ahead), or a genuine
  message delivered twice; or an attitude sample of any angles and plausible time. Every
  genuine round is fused, at the round's time, within the latency bound, except the round or
  window it arrived in and the one after, and the one at its own time (a batch without a
  beacon_seq is grouped in a window of its own policy, shared/tracking/assembler.py: it does not
  change how the rounds are grouped). A message stamped ahead of the stream no longer holds the
  genuine rounds back until real time reaches its time: the open round it made is dropped by
  the next genuine batch (shared/tracking/rounds.SequenceRounds), and an update it made is
  undone by the next genuine round (FormationTracker, `rolled_back`). Which message is genuine
  is not for the fuser to know: authenticating publishers (issue 9, security) is what keeps a
  forgery out altogether.

1000 examples per property (the `ci` hypothesis profile, tests/unit/conftest.py).
"""

from __future__ import annotations

import functools
from pathlib import Path

import msgspec
import numpy as np
from cofuse.services.fuse import cli
from cofuse.services.fuse.fusion import Fuser
from cofuse.shared.clock import MAX_BEHIND_NS, READING_MAX_AHEAD_NS
from cofuse.shared.messages import (
    MAX_TIME_NS,
    AttitudeSample,
    PathLossModelMsg,
    RssBatch,
    encode,
)
from cofuse.shared.pathloss import PAPER_LOG
from cofuse.shared.service import Counters
from cofuse.shared.site import load_site
from cofuse.shared.tracking.assembler import EpochAssembler
from cofuse.shared.tracking.attitude import AttitudeBuffer
from cofuse.shared.tracking.rounds import SEQ_MODULUS, GroupingSettings
from cofuse.shared.tracking.settings import TrackingSettings
from hypothesis import given
from hypothesis import strategies as st

SITE = load_site(Path(__file__).resolve().parents[2] / "configs" / "site.toml")
CART = SITE.formation_by_name["cart1"]
RN = list(SITE.rn_names)
RN_POSITIONS = SITE.rn_positions
T0 = 1_800_000_000_000_000_000
PERIOD = 100_000_000
"""A beacon every 0.1 s, as the coordinator sends them: batches come faster than the idle
timeout, so only the sequence rules (not the idle close) can end a round a forgery opened."""
SLOW_PERIOD = 400_000_000
"""A beacon every 0.4 s (one schedule): its rounds span more than the clock tolerance, so a
message stamped as far ahead as it allows still has genuine rounds after its time."""
ROUNDS = 7
SETTINGS = TrackingSettings()
MODEL = PathLossModelMsg(t_ns=1, kind="log", A=PAPER_LOG.A, n=PAPER_LOG.n, sigma=PAPER_LOG.sigma,
                         n_samples=100, residual_sigma=PAPER_LOG.sigma, fitted_at_ns=1)
TICK_S = 0.05
"""How often the simulated fuser loop passes without input (release_due)."""
TAIL_S = 1.0
"""How long the loop runs on after the last genuine message: every round waiting for attitude
or idle time is released by then (max_attitude_age and epoch_timeout are below it)."""
WINDOW_NS = SETTINGS.window_ns + SETTINGS.lateness_ns
"""How long after its start a window of readings closes (by the reading clock)."""
LATENCY_S = max(SETTINGS.max_attitude_age, WINDOW_NS * 1e-9) + SETTINGS.epoch_timeout + TICK_S
"""The longest after its time an estimate may come: a round waits at most the maximum attitude
age for an IMU that went quiet, a window until its end plus lateness, and an open round for the
idle timeout, noticed at the next pass of the loop."""


def host(t_ns: int, node: str) -> np.ndarray:
    """Where cart1's host is at t_ns (walking along the corridor), and `node`'s offset."""
    x = 4.0 + 0.5 * (t_ns - T0) * 1e-9
    return np.array([x, 3.0]) + np.array(CART.body_offsets[CART.nodes.index(node)])


def readings(node: str, t_ns: int, rns: list[str]) -> list[float]:
    position = host(t_ns, node)
    index = [RN.index(rn) for rn in rns]
    return PAPER_LOG.mean_rss(np.linalg.norm(RN_POSITIONS[index] - position, axis=1)).tolist()


def batch(node: str, seq: int | None, t_ns: int, rns: list[str] = RN, **fields) -> RssBatch:
    return RssBatch(t_ns=t_ns, gateway="gw0", formation="cart1", node=node, beacon_seq=seq,
                    rn=rns, rss_dbm=readings(node, t_ns, rns), **fields)


def attitude(node: str, t_ns: int, yaw: float = 0.0, formation: str = "cart1") -> AttitudeSample:
    return AttitudeSample(t_ns=t_ns, formation=formation, node=node, roll=0.0, pitch=0.0, yaw=yaw)


def wall(t_ns: int) -> float:
    """The simulated wall time (monotonic seconds) at which a message stamped t_ns arrives."""
    return (t_ns - T0) * 1e-9 + 0.002


# Genuine traffic: (wall time of arrival, inbox kind, message), in arrival order.

def coordinator_rounds(imu: str, period: int = PERIOD) -> tuple:
    """ROUNDS beacons of cart1 `period` apart, each reported by both nodes; `imu`: "none",
    "before" (both nodes' attitude arrives just before the readings), "after" (it arrives with
    the next round's readings: every round waits for it), "host" (only the host has one)."""
    out = []
    for k in range(ROUNDS):
        t = T0 + k * period
        nodes = CART.nodes if k % 2 == 0 else CART.nodes[::-1]
        samples = {"none": [], "host": [CART.nodes[0]]}.get(imu, CART.nodes)
        rss = [(wall(t), "rss", batch(node, 1000 + k, t)) for node in nodes]
        att = [(wall(t), "attitude", attitude(node, t)) for node in samples]
        if imu == "after":
            att = [(wall(t + period), kind, m) for _, kind, m in att]
        out += att + rss if imu != "after" else rss + att
    out.sort(key=lambda item: item[0])  # stable: each key keeps its order
    return tuple(out)


SCAN_NS = 100_000_000


def scanner_readings() -> tuple:
    """Independent readings without a beacon_seq: every 0.1 s one node of cart1 reports what
    three RNs heard, for ROUNDS windows' worth of time."""
    out = []
    for k in range(ROUNDS * SETTINGS.window_ns // SCAN_NS):
        t = T0 + k * SCAN_NS
        node = CART.nodes[k % 2]
        rns = [RN[(k + j) % len(RN)] for j in (0, 3, 6)]
        out.append((wall(t), "rss", batch(node, None, t, rns)))
    return tuple(out)


SCHEDULES = {name: coordinator_rounds(name) for name in ("none", "before", "after", "host")}
SCHEDULES["slow"] = coordinator_rounds("before", SLOW_PERIOD)
SCHEDULES["scanners"] = scanner_readings()
SPAN = dict.fromkeys(SCHEDULES, PERIOD) | {"slow": SLOW_PERIOD, "scanners": WINDOW_NS}
"""How far apart the schedule's estimates are: a round, or a window and its lateness."""


def run(deliveries) -> list[tuple[float, object]]:
    """Feed `deliveries` ((wall s, kind, message or payload bytes), in order) to a fresh Fuser as
    `cofuse fuse` does, then let its loop run on for TAIL_S; (wall s, Estimate) as published."""
    clock = {"now": 0.0}
    fuser = Fuser(SITE, [CART], SETTINGS, MODEL, Counters(cli.COUNTERS),
                  clock=lambda: T0 + round(clock["now"] * 1e9))
    out = []

    def publish(now: float, estimates) -> None:
        out.extend((now, estimate) for estimate in estimates)

    def loop_until(now: float) -> None:
        while clock["now"] + TICK_S <= now:
            clock["now"] += TICK_S
            publish(clock["now"], fuser.release_due(clock["now"]))
        clock["now"] = max(clock["now"], now)

    for now, kind, message in deliveries:
        loop_until(now)
        payload = message if isinstance(message, bytes) else encode(message)
        publish(clock["now"], fuser.take([(kind, payload)], clock["now"]))
        publish(clock["now"], fuser.release_due(clock["now"]))
    loop_until(clock["now"] + TAIL_S)
    return out


@functools.cache
def genuine_estimates(schedule: str) -> tuple:
    return tuple(run(SCHEDULES[schedule]))


def test_genuine_traffic_gives_one_estimate_per_round_within_the_latency_bound():
    for name in SCHEDULES:
        estimates = genuine_estimates(name)
        times = [e.t_ns for _, e in estimates]
        assert len(times) == len(set(times)) == ROUNDS, name
        assert all(now - wall(e.t_ns) <= LATENCY_S for now, e in estimates), name


def insert(schedule: tuple, hostile: list[tuple[int, str, object]]) -> list:
    """`schedule` with each (position, kind, message) of `hostile` delivered just after the
    genuine message at that position (modulo its length), at the same wall time."""
    out = list(schedule)
    for position, kind, message in sorted(hostile, key=lambda h: h[0] % len(schedule),
                                          reverse=True):
        at = position % len(schedule)
        out.insert(at + 1, (schedule[at][0], kind, message))
    return out


# Hostile messages. Times are drawn as offsets from the fuser's clock at arrival, resolved in
# `stamped` (the clock is only known once the position is).

KINDS = st.sampled_from(["rss", "attitude"])
NODES = st.sampled_from(list(CART.nodes))
NAN = float("nan")


def stamped(message: object, now_ns: int, offset: int) -> object:
    """`message` with its times set `offset` from `now_ns` (the receiver's clock); as bytes when
    that time is beyond what a valid message holds (as a hostile publisher would send it)."""
    if not isinstance(message, RssBatch | AttitudeSample):
        return message
    t = max(0, now_ns + offset)
    times = {"t_ns": t}
    if isinstance(message, RssBatch):
        times["rss_t_ns"] = [max(0, t - k) for k in range(len(message.rss_t_ns))]
    if t > MAX_TIME_NS:
        return msgspec.msgpack.encode(msgspec.to_builtins(message) | times)
    return msgspec.structs.replace(message, **times)


# Offsets outside the tolerance: just beyond it, far beyond it, and the extremes of the field.
IMPLAUSIBLE = st.sampled_from([READING_MAX_AHEAD_NS + 1, 10 * READING_MAX_AHEAD_NS,
                               10 * 365 * 86400 * 10**9, (1 << 63) - 1, -MAX_BEHIND_NS - 1,
                               -T0, -10 * MAX_BEHIND_NS])
# Plausible offsets: mostly near the genuine traffic, where a forgery can do most harm, and the
# edges of the tolerance.
PLAUSIBLE = st.integers(-2 * PERIOD, READING_MAX_AHEAD_NS) | st.sampled_from(
    [READING_MAX_AHEAD_NS, -MAX_BEHIND_NS, -MAX_BEHIND_NS // 2, 0, PERIOD // 4, -PERIOD // 4])
SEQS = st.none() | st.sampled_from([999, 1000, 1001, 1002, 1005, 31000, 65535, 0]) | st.integers(
    0, 1 << 40)
RSS = st.floats(-130.0, 10.0) | st.sampled_from([-120.0, -1e-9, 0.0, -60.0])
ANY_RN = st.sampled_from(RN + ["rn99", "mn1a", ""])
ANGLES = st.floats(-10.0, 10.0)


@st.composite
def forged_batches(draw, formation=st.just("cart1"), node=NODES) -> RssBatch:
    rns = draw(st.lists(ANY_RN, min_size=0, max_size=12))
    with_times = draw(st.booleans()) and rns
    return RssBatch(t_ns=0, gateway=draw(st.sampled_from(["gw0", "evil"])),
                    formation=draw(formation), node=draw(node), beacon_seq=draw(SEQS), rn=rns,
                    rss_dbm=draw(st.lists(RSS, min_size=len(rns), max_size=len(rns))),
                    rss_t_ns=[0] * len(rns) if with_times else [])


FORGED_BATCHES = forged_batches()
FORGED_ATTITUDE = st.builds(attitude, NODES, st.just(0), ANGLES)

# Messages the fuser must drop whole: not valid on the wire, of another formation or node, or
# stamped outside the tolerance.
JUNK_BYTES = st.binary(max_size=40)
INVALID = st.sampled_from([
    b"", b"\xc0", b"\x80", msgspec.msgpack.encode({"t_ns": -1}),
    msgspec.msgpack.encode({"t_ns": T0, "formation": "cart1", "node": "mn1a", "rn": ["rn01"],
                            "rss_dbm": [NAN], "gateway": "gw0", "beacon_seq": 1001}),
    msgspec.msgpack.encode({"t_ns": T0, "formation": "cart1", "node": "mn1a", "rn": ["rn01"],
                            "rss_dbm": [], "gateway": "gw0", "beacon_seq": 1001}),
    msgspec.msgpack.encode({"t_ns": T0, "formation": "cart1", "node": "mn1a", "roll": NAN,
                            "pitch": 0.0, "yaw": 0.0}),
    msgspec.msgpack.encode({"t_ns": "soon", "formation": "cart1", "node": "mn1a", "roll": 0.0,
                            "pitch": 0.0, "yaw": 0.0}),
    msgspec.msgpack.encode({"t_ns": (1 << 64) - 1, "formation": 3}),
    msgspec.msgpack.encode(msgspec.to_builtins(batch("mn1a", 1001, T0)) | {"schema": 9}),
])
OTHER_FORMATION = forged_batches(formation=st.sampled_from(["cart2", "ghost", ""]))
OTHER_NODE = forged_batches(node=st.sampled_from(["mn2a", "ghost", "rn01"]))
OTHER_ATTITUDE = st.builds(attitude, st.sampled_from(["mn2a", "ghost", "mn1a"]), st.just(0),
                           ANGLES, st.sampled_from(["cart2", "ghost"]))


@st.composite
def dropped(draw, schedule: str) -> tuple[int, str, object, int]:
    """(position, inbox kind, message or bytes, time offset) of a message dropped whole."""
    position = draw(st.integers(0, 1 << 10))
    choice = draw(st.sampled_from(["bytes", "invalid", "swapped", "formation", "node", "time"]))
    if choice == "bytes":
        return position, draw(KINDS), draw(JUNK_BYTES), 0
    if choice == "invalid":
        return position, draw(KINDS), draw(INVALID), 0
    if choice == "swapped":  # a genuine message on the other key
        _, kind, message = SCHEDULES[schedule][position % len(SCHEDULES[schedule])]
        return position, {"rss": "attitude", "attitude": "rss"}[kind], message, 0
    if choice == "formation":
        return position, draw(KINDS), draw(OTHER_FORMATION | OTHER_ATTITUDE), 0
    if choice == "node":
        return position, "rss", draw(OTHER_NODE), 0
    message = draw(FORGED_BATCHES | FORGED_ATTITUDE)
    kind = "rss" if isinstance(message, RssBatch) else "attitude"
    return position, kind, message, draw(IMPLAUSIBLE)


def hostile_traffic(schedule: str, hostile) -> list:
    """The schedule with the hostile messages in, their times resolved against the clock at
    their arrival."""
    genuine = SCHEDULES[schedule]
    resolved = []
    for position, kind, message, offset in hostile:
        now_ns = T0 + round(genuine[position % len(genuine)][0] * 1e9)
        resolved.append((position, kind, stamped(message, now_ns, offset)))
    return insert(genuine, resolved)


SCHEDULE_NAMES = st.sampled_from(sorted(SCHEDULES))


@given(data=st.data())
def test_dropped_messages_change_no_estimate(data):
    schedule = data.draw(SCHEDULE_NAMES)
    hostile = data.draw(st.lists(dropped(schedule), min_size=1, max_size=6))
    estimates = run(hostile_traffic(schedule, hostile))
    assert [e for _, e in estimates] == [e for _, e in genuine_estimates(schedule)]


def test_without_the_clock_check_a_time_beyond_int64_is_dropped_not_a_crash():
    # It overflowed numpy in EpochAssembler (OverflowError), ending `cofuse fuse
    # --no-clock-check`; messages.decode now refuses times outside int64.
    counters = Counters(cli.COUNTERS)
    fuser = Fuser(SITE, [CART], SETTINGS, MODEL, counters)
    payload = msgspec.msgpack.encode(msgspec.to_builtins(batch("mn1a", 1, T0)) | {"t_ns": 1 << 63})
    assert fuser.take([("rss", payload), ("attitude", payload)], 0.0) == []
    assert counters["malformed"] == 2


def test_a_forged_batch_of_many_old_readings_does_not_move_the_track_a_year_ahead():
    # 300 readings stamped a year back (within the clock tolerance) joining the first round: the
    # sum of the readings' time offsets overflowed int64 (shared/tracking/rounds._Accumulator)
    # and wrapped to a round 11 months ahead, where the new track started; every genuine round
    # after it was dropped as older than the track. Now the round is as old as its readings'
    # mean; the next one is held as a candidate time base (FormationTracker), and the rest fused.
    old = T0 - MAX_BEHIND_NS + 10**9
    forgery = RssBatch(t_ns=old, gateway="evil", formation="cart1", node="mn1b", beacon_seq=1000,
                       rn=["rn01"] * 300, rss_dbm=[-60.0] * 300)
    genuine = SCHEDULES["none"]
    estimates = run(insert(genuine, [(0, "rss", forgery)]))
    fused = {e.t_ns for _, e in estimates}
    assert all(T0 + k * PERIOD in fused for k in range(2, ROUNDS))
    assert max(fused) == T0 + (ROUNDS - 1) * PERIOD


@st.composite
def forged(draw, schedule: str) -> tuple[int, str, object, int]:
    """(position, kind, message, time offset) of one well-formed message of cart1's own nodes
    with a plausible time, or a genuine message delivered a second time, later."""
    position = draw(st.integers(0, 1 << 10))
    genuine = SCHEDULES[schedule]
    choice = draw(st.sampled_from(["batch", "batch", "attitude", "replay"]))
    if choice == "replay":
        earlier = draw(st.integers(0, position % len(genuine)))
        _, kind, message = genuine[earlier]
        return position, kind, message, None
    if choice == "attitude":
        return position, "attitude", draw(FORGED_ATTITUDE), draw(PLAUSIBLE)
    return position, "rss", draw(FORGED_BATCHES), draw(PLAUSIBLE)


def forged_time(message: object) -> int:
    """The latest time a message carries."""
    if isinstance(message, RssBatch):
        return max([message.t_ns, *message.rss_t_ns])
    return message.t_ns


@given(data=st.data())
def test_one_forged_message_stops_estimates_for_at_most_a_round(data):
    schedule = data.draw(SCHEDULE_NAMES)
    position, kind, message, offset = data.draw(forged(schedule))
    genuine = SCHEDULES[schedule]
    arrival_ns = T0 + round(genuine[position % len(genuine)][0] * 1e9)
    if offset is not None:
        message = stamped(message, arrival_ns, offset)
    estimates = run(insert(genuine, [(position, kind, message)]))
    fused = {e.t_ns: now for now, e in estimates}
    # What may be lost: the round or window open when it came and the one after it, and the
    # round or window at its own time; not the rounds in between when it is stamped ahead.
    span = SPAN[schedule]
    kept = [e.t_ns for _, e in genuine_estimates(schedule)
            if abs(e.t_ns - arrival_ns) > span and abs(e.t_ns - forged_time(message)) > span]
    assert all(t in fused for t in kept), sorted(set(kept) - set(fused))
    assert all(fused[t] - wall(t) <= LATENCY_S for t in kept)


# Offline (`cofuse track`): the assembler reads a recording's messages in time order, with no
# clock to check times against. Whatever batches of the formation's own nodes are mixed in — any
# beacon_seq, any time from 0 to the far future, any readings — and whatever attitude samples,
# every genuine round at least a period away from every forged time is released as an epoch at
# its time with exactly its readings.

@given(forged=st.lists(st.tuples(FORGED_BATCHES | FORGED_ATTITUDE,
                                 st.integers(-2 * PERIOD, ROUNDS * PERIOD)
                                 | st.sampled_from([-T0, 1 << 62])), max_size=4),
       imu=st.booleans())
def test_offline_every_round_away_from_a_forgery_is_an_epoch_with_its_readings(forged, imu):
    events = []
    for k in range(ROUNDS):
        t = T0 + k * PERIOD
        events += [(t, 0, attitude(node, t)) for node in CART.nodes if imu]
        events += [(t, 1, batch(node, 1000 + k, t)) for node in CART.nodes]
    forged = [(msgspec.structs.replace(m, t_ns=T0 + offset, rss_t_ns=[T0 + offset] * len(
        m.rss_t_ns)) if isinstance(m, RssBatch) else msgspec.structs.replace(m, t_ns=T0 + offset))
              for m, offset in forged]
    events += [(m.t_ns, 0 if isinstance(m, AttitudeSample) else 1, m) for m in forged]
    events.sort(key=lambda e: e[:2])  # time order, attitude first at equal times (stable)
    buffer = AttitudeBuffer(SETTINGS.max_attitude_age_ns)
    assembler = EpochAssembler("cart1", CART.nodes, RN, buffer, GroupingSettings("sequence"))
    epochs = []
    for t, _, message in events:
        if isinstance(message, AttitudeSample):
            buffer.add(message.node, t, message.roll, message.pitch, message.yaw)
            epochs += assembler.release(t)
        else:
            epochs += assembler.add(message)
    epochs += assembler.flush()
    by_time = {epoch.t_ns: epoch for epoch in epochs}
    for k in range(ROUNDS):
        t = T0 + k * PERIOD
        if any(abs(t - m.t_ns) <= PERIOD for m in forged):
            continue
        if k == 0 and any(isinstance(m, RssBatch) and m.beacon_seq is not None
                          and m.beacon_seq % SEQ_MODULUS == 1000 for m in forged):
            # A batch of the first round's beacon_seq read before it, however long before, opens
            # that round: sequence numbers alone group a round, so the genuine batches join it,
            # and a forged batch of one node counts as that node's report.
            continue
        assert t in by_time, k
        expected = np.array([readings(node, t, RN) for node in CART.nodes])
        np.testing.assert_array_equal(by_time[t].z, expected)
