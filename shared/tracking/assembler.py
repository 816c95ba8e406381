"""One formation's readings into Epochs: the round-grouping policy (shared/tracking/rounds.py)
and the wait for each epoch's attitude, all in message time."""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from cofuse.shared.tracking.attitude import (
    AttitudeBuffer,
)
from cofuse.shared.tracking.rounds import (
    GroupingSettings,
    Layout,
    Round,
    RoundCounters,
    SequenceRounds,
    WindowRounds,
    choose_grouping,
)
from numpy.typing import NDArray

Array = NDArray[np.float64]

RnList = tuple[NDArray[np.int64], bool, Layout]
"""What an RN list of a batch gives: (RN indices, -1 unknown; all known; Layout)."""

RN_LIST_CACHE = 64
"""Distinct RN lists whose indices an assembler keeps: a coordinator sends one list, a set of
scanners a few; forged ones cannot grow it beyond this."""


@dataclass(slots=True)
class Epoch:
    """One formation's readings for one update: a coordinator round or a window of readings
    (shared/tracking/rounds.py), with the attitude at its time.

    `z` (M, N) dBm, the mean of `count` (M, N) readings per link, NaN = not heard. `beacon_seq`
    is the coordinator's counter, None for a window. `attitude` (M, 3) roll/pitch/yaw in radians
    per node, row 0 being the carrier's attitude used for the geometry (see `EpochAssembler`), or
    None when the formation never had one. `attitude_stale` is True when no sample was within the
    maximum age (the last known or zero attitude was used, or none exists); `attitude_age_ns` is
    |t − t_sample| of the carrier attitude, -1 when none.

    Not frozen, though nothing changes an epoch once made: a frozen dataclass's __init__ sets
    each field through object.__setattr__, five times the cost, and a fuser makes thousands a
    second.
    """

    formation: str
    t_ns: int
    beacon_seq: int | None
    z: Array
    attitude: Array | None
    attitude_stale: bool
    attitude_age_ns: int
    count: NDArray[np.int64] | None = None

    @property
    def carrier_attitude(self) -> Array:
        return np.zeros(3) if self.attitude is None else self.attitude[0]

    @property
    def readings(self) -> int:
        """Readings this epoch combines."""
        if self.count is None:
            return int(np.count_nonzero(np.isfinite(self.z)))
        return int(self.count.sum())

    @property
    def anchors(self) -> int:
        """Distinct reference nodes heard by any node of the formation."""
        return int(np.count_nonzero(np.isfinite(self.z).any(axis=0)))

def _round_time(r: Round) -> int:
    return r.t_ns


class BeaconBatch(Protocol):
    """What the assembler reads from an RSS batch; messages.RssBatch has these fields."""

    t_ns: int
    formation: str
    node: str
    beacon_seq: int | None
    rn: list[str]
    rss_dbm: list[float]

    def reading_times(self) -> list[int]: ...

@dataclass
class AssemblerCounters:
    """Inputs the assembler dropped or merged, by reason (readings unless said otherwise)."""

    unknown_node: int = 0
    """Batches of a node that is not in the formation."""
    unknown_rn: int = 0
    bad_reading: int = 0
    """Readings outside [-120, 0) dBm."""
    no_beacon_seq: int = 0
    """Readings without a beacon_seq under `--grouping sequence`."""

class EpochAssembler:
    """Groups one formation's readings into Epochs with the policy of shared/tracking/rounds.py
    (`grouping`: "auto" takes each batch by its shape — with a `beacon_seq` into coordinator
    rounds, without one into windows of message time — so that no single batch, forged or not,
    changes how the others are grouped; "sequence" drops batches without a round, counted in
    `no_beacon_seq`; "window" groups every batch by its readings' times).

    A closed round waits for its attitude before it is released as an Epoch: until every node
    of the formation that has an IMU (has ever delivered a sample) has delivered one at or after
    t. Each node's samples arrive in time order, so the two samples bracketing t are then known,
    and the choice below is a function of message time only: the same for a live fuser, whose
    RSS and attitude arrive on separate threads in any interleaving, and for `cofuse track`,
    which reads them sorted. A round also stops waiting (a node's IMU went quiet) once the
    attitude clock — `release`'s `clock_ns`, the newest attitude sample time seen from any node
    — is past t + the buffer's maximum age: a sample of the quiet node arriving later could only
    be fresh if it was delayed that much behind the other IMUs' samples. And it stops waiting on
    `release_all()` / `flush()` (the live fuser's bounded wall-clock wait when no IMU reports at
    all, and the end of a stream). These two are the only paths on which a live fuser can differ
    from an offline run: a sample still in flight then is missed. Rounds are released in time
    order (the order they closed, but for a round stamped ahead of the rounds closed after it,
    which would otherwise hold them back until real time reached its time).

    Attitude rule, at release: each node gets the sample nearest to the epoch time among the two
    bracketing it, within the buffer's maximum age. The carrier attitude (row 0, which the
    geometry uses) is the host's, else the first node's in formation order that has one — the
    carrier is rigid, so every node's IMU sees the same attitude. When no node has a fresh
    sample the epoch is flagged stale and uses the formation's last carrier attitude, else zeros
    (level, facing +x); nodes without a fresh sample of their own get the carrier attitude.
    Without any attitude ever seen for the formation, `attitude` is None (a one-node formation
    needs none).
    """

    def __init__(self, formation: str, nodes: Sequence[str], rn_names: Sequence[str],
                 attitude: AttitudeBuffer | None = None,
                 grouping: GroupingSettings = GroupingSettings()) -> None:
        self.formation = formation
        self.nodes = tuple(nodes)
        self.rn_names = tuple(rn_names)
        self._node_index = {name: i for i, name in enumerate(self.nodes)}
        self._rn_index = {name: j for j, name in enumerate(self.rn_names)}
        self.attitude = attitude
        self.grouping = grouping
        self._with_seq = choose_grouping(grouping.grouping, True)
        """The policy of a batch with a `beacon_seq` (looked up once: every batch asks)."""
        self.counters = AssemblerCounters()
        self.rounds: SequenceRounds | None = None
        self.windows: WindowRounds | None = None
        """The policies in use, made when a batch of their shape first comes."""
        self._rn_lists: dict[tuple[str, ...], RnList] = {}
        """RN list of a batch → (RN indices, -1 unknown; all known; Layout)."""
        self._last_rn_list: tuple[list[str], RnList] | None = None
        """The last RN list looked up and what it gave: a receiver's next batch has the same
        list, and comparing two lists is cheaper than hashing a fresh one (its names are new
        strings, whose hashes are not computed yet)."""
        self._held: deque[Round] = deque()
        """Closed rounds waiting for their attitude, oldest first."""
        self._last_carrier: tuple[float, float, float] | None = None

    @property
    def held(self) -> int:
        """Closed rounds waiting for their attitude."""
        return len(self._held)

    @property
    def oldest_held_ns(self) -> int:
        """The time of the oldest round waiting for its attitude (needs `held`)."""
        return self._held[0].t_ns

    def release_after(self) -> int | None:
        """The attitude clock past which the oldest held round stops waiting (None: none held,
        or no attitude to wait for)."""
        held, buffer = self._held, self.attitude
        if not held or buffer is None:
            return None
        return held[0].t_ns + buffer.max_age_ns

    @property
    def round_counters(self) -> RoundCounters:
        """What the grouping did, over the assembler's life."""
        policies = [p.counters for p in (self.rounds, self.windows) if p is not None]
        return RoundCounters(**{name: sum(getattr(c, name) for c in policies)
                                for name in RoundCounters.__dataclass_fields__})

    @property
    def is_open(self) -> bool:
        """Whether a round is still collecting readings."""
        return any(p is not None and p.is_open for p in (self.rounds, self.windows))

    def add(self, batch: BeaconBatch) -> list[Epoch]:
        """Take one batch; the epochs released (rounds it closed whose attitude is known)."""
        node = self._node_index.get(batch.node)
        if node is None or batch.formation != self.formation:
            self.counters.unknown_node += 1
            return []
        rn, rss, times, layout = self._readings(batch)
        seq = batch.beacon_seq
        # A coordinator's batch once its rounds exist: the usual case, without a look-up.
        policy = (self.rounds if seq is not None and self.rounds is not None
                  else self._policy_for(batch))
        if policy is None:
            self.counters.no_beacon_seq += len(rn)
            return []
        if isinstance(policy, SequenceRounds):
            rounds = policy.add(node, int(seq), rn, rss, times, int(batch.t_ns), layout)
        else:
            if isinstance(times, int):
                times = np.full(len(rn), times, dtype=np.int64)
            rounds = policy.add(node, rn, np.asarray(rss, dtype=np.float64), times)
        if not rounds:
            return []
        held = self._held
        if len(rounds) == 1 and (not held or held[-1].t_ns <= rounds[0].t_ns):
            held.append(rounds[0])  # the usual case, in time order
        else:
            self._hold(rounds)
        return self.release()

    def _readings(self, batch: BeaconBatch
                  ) -> tuple[NDArray[np.int64], Array | list[float], int | NDArray[np.int64], int]:
        """The batch's readings of known RNs within the physical range: (RN index, dBm, t_ns —
        one time when every reading was taken at the batch's —, the Layout of the indices).

        A receiver sends the same RN list batch after batch, so its indices are looked up once
        per list; the range is checked in one pass over the list in the common case that every
        reading is in it."""
        last = self._last_rn_list
        if last is not None and batch.rn == last[0]:
            known = last[1]
        else:
            known = self._rn_list(batch.rn)
            self._last_rn_list = (list(batch.rn), known)
        rn, all_known, layout = known
        rss = batch.rss_dbm
        listed = batch.reading_times()
        times: int | NDArray[np.int64] = batch.t_ns
        if listed and listed.count(listed[0]) != len(listed):
            times = np.asarray(listed, dtype=np.int64)
        elif listed:
            times = int(listed[0])
        # Every reading in range, in three C-level passes: a NaN can hide from min and max (it
        # compares False) but not from the sum, which is finite once the rest is in range.
        if (all_known and rss and min(rss) >= -120.0 and max(rss) < 0.0
                and math.isfinite(sum(rss))):
            return rn, rss, times, layout
        rss = np.asarray(rss, dtype=np.float64)
        valid = (rn >= 0) & (rss >= -120.0) & (rss < 0.0)  # NaN compares False: not valid
        if not valid.all():
            self.counters.unknown_rn += int(np.count_nonzero(rn < 0))
            self.counters.bad_reading += int(np.count_nonzero((rn >= 0) & ~valid))
            rn, rss = rn[valid], rss[valid]
            if not isinstance(times, int):
                times = times[valid]
            layout = min(layout, Layout.UNIQUE)  # a subset: no longer every RN
        return rn, rss, times, layout

    def _rn_list(self, rn_names: list[str]) -> RnList:
        """(RN indices, -1 unknown; all known; Layout) of a batch's RN list."""
        names = tuple(rn_names)
        known = self._rn_lists.get(names)
        if known is None:
            if len(self._rn_lists) >= RN_LIST_CACHE:
                self._rn_lists.clear()  # a stream of forged lists: start over, stay bounded
            index = self._rn_index
            rn = np.fromiter((index.get(name, -1) for name in names), dtype=np.int64,
                             count=len(names))
            layout = Layout.REPEATS
            if len(set(names)) == len(names):
                in_order = (len(rn) == len(self.rn_names)
                            and bool((rn == np.arange(len(rn))).all()))
                layout = Layout.ALL_IN_ORDER if in_order else Layout.UNIQUE
            known = self._rn_lists[names] = (rn, bool((rn >= 0).all()), layout)
        return known

    def _policy_for(self, batch: BeaconBatch) -> SequenceRounds | WindowRounds | None:
        """The policy of the batch's shape (auto), or the one asked for; None when a batch
        without a round meets `--grouping sequence`."""
        if batch.beacon_seq is not None:
            if self._with_seq == "sequence":
                if self.rounds is None:
                    self.rounds = SequenceRounds(len(self.nodes), len(self.rn_names))
                return self.rounds
        elif self.grouping.grouping == "sequence":
            return None
        if self.windows is None:
            self.windows = WindowRounds(len(self.nodes), len(self.rn_names),
                                        self.grouping.window_ns, self.grouping.lateness_ns)
        return self.windows

    def release(self, clock_ns: int | None = None) -> list[Epoch]:
        """The held rounds whose attitude is now known, or — with the attitude clock `clock_ns`
        (the newest attitude sample time) past their time by more than the maximum attitude age
        — that waited long enough."""
        held, buffer = self._held, self.attitude
        out: list[Epoch] = []
        if buffer is None:  # no attitude to wait for
            while held:
                out.append(self._epoch(held.popleft()))
            return out
        # Looked up once, not per round: this runs on every attitude sample.
        waited_ns = None if clock_ns is None else clock_ns - buffer.max_age_ns
        while held:
            t_ns = held[0].t_ns
            if not ((waited_ns is not None and waited_ns > t_ns)
                    or buffer.reported_from(self.nodes, t_ns)):
                break
            out.append(self._epoch(held.popleft()))
        return out

    def release_all(self) -> list[Epoch]:
        """Every held round, with whatever attitude has arrived."""
        out = [self._epoch(held) for held in self._held]
        self._held.clear()
        return out

    def close_idle(self, idle_ns: int) -> list[Epoch]:
        """What `idle_ns` without a reading closes: a coordinator round, however incomplete;
        the windows a reading `idle_ns` after the newest one would close. The epochs released."""
        closed = self.rounds.close() if self.rounds is not None else []
        if self.windows is not None and self.windows.clock_ns is not None:
            closed += self.windows.close_until(self.windows.clock_ns + idle_ns)
        self._hold(closed)
        return self.release()

    def close(self) -> list[Epoch]:
        """Close the open round, if any, however incomplete; the epochs released."""
        self._hold(self._close_all())
        return self.release()

    def flush(self) -> list[Epoch]:
        """Close the open round and release every round (the end of a stream)."""
        self._hold(self._close_all())
        return self.release_all()

    def _close_all(self) -> list[Round]:
        return [r for p in (self.rounds, self.windows) if p is not None for r in p.close()]

    def _hold(self, rounds: list[Round]) -> None:
        # Held in time order: rounds close in time order, except when both policies run
        # (batches of both shapes: a forged one, or two kinds of receiver) or a round stamped
        # ahead of the stream closed before the genuine ones after it (SequenceRounds). Those
        # then wait for their attitude behind the genuine rounds, not in front of them.
        held = self._held
        for r in rounds:
            if not held or held[-1].t_ns <= r.t_ns:
                held.append(r)
            else:
                bisect.insort(held, r, key=_round_time)

    def _epoch(self, held: Round) -> Epoch:
        attitude, stale, age = self._attitude_at(held.t_ns)
        return Epoch(self.formation, held.t_ns, held.beacon_seq, held.z, attitude, stale, age,
                     held.count)

    def _attitude_at(self, t_ns: int) -> tuple[Array | None, bool, int]:
        buffer = self.attitude
        fresh = None if buffer is None else buffer.nearest_values(self.nodes, t_ns)
        if fresh is None:
            return None, True, -1
        if None not in fresh:  # every node has a fresh sample: the usual case
            carrier = fresh[0]
            rows = np.array([f[0] for f in fresh])
        else:
            carrier = next((f for f in fresh if f is not None), None)
            if carrier is None:
                last = self._last_carrier
                fallback = np.zeros(3) if last is None else last
                return np.tile(fallback, (len(self.nodes), 1)), True, -1
            rows = np.array([carrier[0]] + [f[0] if f is not None else carrier[0]
                                            for f in fresh[1:]])
        self._last_carrier = carrier[0]
        return rows, False, int(carrier[1])
