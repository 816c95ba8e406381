"""How one formation's readings become rounds: the round-grouping policies.

A reading is (time, receiver, transmitter, RSS). Receivers report in two shapes, and each has its
policy:

- **`SequenceRounds`** — a coordinator round: the batches of one beacon (one per mobile node,
  each carrying its node's own `beacon_seq`, SPEC §3). A round closes when every node of the
  formation reported, when a batch of another round arrives, or when it is closed from outside
  (the live fuser's idle timeout, the end of a stream). Several readings of one link in a round
  are combined, never dropped. Sequence numbers are trusted only as far as time agrees with
  them: each node's counter is mapped to the formation's rounds through an offset that time
  re-anchors (a node that rebooted alone, nodes powered up at different times), a batch whose
  sequence is older than the open round's but whose time is later is a counter that restarted
  and starts a new round at once, an open round stamped ahead of the batches that follow it is
  dropped (see the class), all counted in `sequence_restarts`; a batch older in both is late.
  Sequence numbers skipped between two rounds are rounds that never arrived (`missing_rounds`),
  when that many rounds fit in the time between them (`MIN_ROUND_PERIOD_NS`): loss before the
  fuser is not silent.
- **`WindowRounds`** — receivers on their own clocks (BLE scanners, phones scanning access
  points): readings grouped by fixed windows of message time, `[k·W, (k+1)·W)`, per formation.
  A window closes once a reading at or after its end plus `lateness` has been seen (the
  formation's reading clock), so a reading delayed by up to `lateness` behind another receiver's
  still joins its window; the windows are a function of message time only, the same for a live
  fuser and for `cofuse track`. A reading for a window already closed is late.

Combining: the readings of one link (node i, RN j) in one round are averaged in dB; the round
keeps how many were averaged (`count`), so the update can weight the mean by its lower variance.
A round's time is the mean of its readings' times: where the readings were, on average, taken
(in a coordinator round every reading of a node shares its batch's time; a window or a round of
several scanners' reports spreads over its width, and its latest reading's time would be up to a
width late for most of them).

`choose_grouping` picks the policy from the data: `beacon_seq` present → rounds, absent →
windows; `--grouping` overrides it.

Each policy only groups: unknown names and out-of-range values are filtered by the caller
(shared/tracking/assembler.EpochAssembler), and the clock checks against far-future times live in the
tracker and the fuser.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np
from cofuse.shared.tracking.settings import TrackingSettings
from numpy.typing import NDArray

Array = NDArray[np.float64]

Grouping = Literal["auto", "sequence", "window"]
GROUPINGS: tuple[str, ...] = ("auto", "sequence", "window")

SEQ_MODULUS = 1 << 16
"""Beacon sequence numbers are u16 on the coordinator's wire (SPEC §3) and wrap."""

MIN_ROUND_PERIOD_NS = 10_000_000
"""No coordinator beacons faster than 100 Hz: a sequence gap is counted as rounds that never
arrived only if that many rounds fit in the time between the two, else it is a counter that
jumped (a reboot, a forged number)."""

DEFAULT_WINDOW_NS = TrackingSettings().window_ns
DEFAULT_LATENESS_NS = TrackingSettings().lateness_ns
"""The settings file's defaults (shared/tracking/settings.py, where they are argued), for callers
that group without one."""


ROUND_SPREAD_NS = 40_000_000
"""How far apart the batches of one beacon round may be stamped: a coordinator relays every
node's report of a beacon within milliseconds, and NTP keeps two gateways within a few; 40 ms is
under half the period of the coordinator's 10 Hz beacons, so a batch of the next round is never
taken for one of this round by its time."""


def seq_newer(a: int, b: int) -> bool:
    """True when sequence number `a` comes after `b` (serial-number arithmetic modulo 2^16)."""
    return 0 < (a - b) % SEQ_MODULUS < SEQ_MODULUS // 2


@dataclass
class Round:
    """One formation's readings grouped for one update.

    `z` (M, N) mean RSS in dBm per link, NaN where not heard; `count` (M, N) how many readings
    each mean combines; `t_ns` the round's time; `beacon_seq` the coordinator's counter (None for
    a window); `complete` False for a coordinator round closed before every node reported."""

    t_ns: int
    beacon_seq: int | None
    z: Array
    count: NDArray[np.int64]
    complete: bool = True

    @property
    def readings(self) -> int:
        return int(self.count.sum())


@dataclass
class RoundCounters:
    """What the grouping did with the readings it was given."""

    readings: int = 0
    """Readings taken into a round."""
    combined: int = 0
    """Readings averaged with an earlier reading of the same link in the same round."""
    late: int = 0
    """Readings of a round already closed (dropped)."""
    sequence_restarts: int = 0
    """Coordinator rounds started because the sequence went back while time went on, nodes'
    counters re-anchored to the round their batch's time put them in, and open rounds dropped as
    ahead of the stream (SequenceRounds)."""
    partial_rounds: int = 0
    """Coordinator rounds closed before every node reported."""
    missing_rounds: int = 0
    """Coordinator rounds that never arrived: the sequence numbers skipped between two rounds
    (see SequenceRounds)."""


class Layout(IntEnum):
    """What a batch's RN indices are, known once per RN list (shared/tracking/assembler.py)."""

    REPEATS = 0
    """Some RN is there twice (a scanner reporting twice in one message)."""
    UNIQUE = 1
    """No RN twice."""
    ALL_IN_ORDER = 2
    """Every RN of the site once, in the site's order: the batch's readings are a row of z."""


_ALL_IN_ORDER = Layout.ALL_IN_ORDER
"""Looked up once: an enum member's attribute look-up costs more than the comparison."""


def _one_each(M: int, N: int) -> NDArray[np.int64]:
    """The counts of a round in which every link was heard once: one read-only array per shape,
    shared by those rounds (a fuser closes thousands a second; its readers only read it)."""
    ones = _ONE_EACH.get((M, N))
    if ones is None:
        ones = _ONE_EACH[M, N] = np.ones((M, N), dtype=np.int64)
        ones.flags.writeable = False
    return ones


_ONE_EACH: dict[tuple[int, int], NDArray[np.int64]] = {}


class _Accumulator:
    """Sums and counts of one round's readings, per link.

    A coordinator round's usual shape — one batch per node, no link twice — is kept as the
    batches' own columns and laid out in (M, N) arrays once, when the round closes: a fuser
    takes thousands of batches a second, and array work per batch costs more than the rest of
    its grouping. A node's second batch, or a batch that repeats a link, folds them into sums
    and counts, which combine any number of readings per link."""

    __slots__ = ("M", "N", "rows", "total", "count", "t_max", "t_base", "t_sum", "n",
                 "in_order", "nodes")

    def __init__(self, M: int, N: int) -> None:
        self.M, self.N = M, N
        self.rows: dict[int, tuple[NDArray[np.int64], Array | list[float]]] = {}
        """Node → (RN indices, dBm) of its one batch, while no link has a second reading."""
        self.total: Array | None = None
        self.count: NDArray[np.int64] | None = None
        self.t_max = -1
        self.t_base: int | None = None
        self.t_sum = 0
        self.n = 0
        """Readings taken."""
        self.in_order = 0
        """Rows whose batch holds every RN in the site's order."""
        self.nodes: set[int] = set()

    def add(self, node: int, rn: NDArray[np.int64], rss: Array | list[float],
            t_ns: int | NDArray[np.int64], counters: RoundCounters,
            layout: Layout = Layout.REPEATS) -> None:
        """Take one batch's readings of `node`: RN indices `rn` (their `layout`), dBm `rss`,
        taken at `t_ns` (one time for all, or one each)."""
        n = len(rn)
        if self.total is None and layout and node not in self.nodes:
            self.rows[node] = (rn, rss)
            if layout == _ALL_IN_ORDER:
                self.in_order += 1
        else:
            self._fold()
            counts = self.count[node]
            if layout or len(set(rn.tolist())) == n:
                started = np.count_nonzero(counts[rn] == 0)
                self.total[node, rn] += rss
                counts[rn] += 1
            else:  # one batch repeats a link (a scanner reporting twice in one message)
                before = counts.copy()
                np.add.at(self.total, (node, rn), rss)
                np.add.at(counts, rn, 1)
                started = np.count_nonzero((before == 0) & (counts > 0))
            counters.combined += n - int(started)
        counters.readings += n
        self.n += n
        self.nodes.add(node)
        if not n:
            return
        # Offsets from the first reading, summed as Python ints: a sum of epoch nanoseconds
        # overflows int64, and so does one of offsets when a reading is years from the first.
        if isinstance(t_ns, int):  # every reading at the batch's time: the coordinator's
            if t_ns > self.t_max:
                self.t_max = t_ns
            if self.t_base is None:
                self.t_base = t_ns
            self.t_sum += (t_ns - self.t_base) * n
            return
        newest = int(t_ns.max())
        if newest > self.t_max:
            self.t_max = newest
        if self.t_base is None:
            self.t_base = int(t_ns[0])
        self.t_sum += sum((t_ns - self.t_base).tolist())

    def _fold(self) -> None:
        """Lay the batches kept as columns out as sums and counts."""
        if self.total is None:
            self.total = np.zeros((self.M, self.N))
            self.count = np.zeros((self.M, self.N), dtype=np.int64)
            for node, (rn, rss) in self.rows.items():
                self.total[node, rn] = rss
                self.count[node, rn] = 1
            self.rows.clear()
            self.in_order = 0

    def mean_time(self) -> int:
        """The mean of the readings' times (the latest batch time when there are none)."""
        return self.t_base + self.t_sum // self.n if self.n else self.t_max

    def result(self) -> tuple[Array, NDArray[np.int64]]:
        """(mean dBm per link, NaN where not heard; readings per link)."""
        if self.total is None and self.in_order == self.M:  # every node heard every RN
            rows = self.rows
            z = np.array([rows[node][1] for node in range(self.M)], dtype=np.float64)
            return z, _one_each(self.M, self.N)
        if self.total is None:
            z = np.full((self.M, self.N), np.nan)
            count = np.zeros((self.M, self.N), dtype=np.int64)
            for node, (rn, rss) in self.rows.items():
                z[node, rn] = rss
                count[node, rn] = 1
            return z, count
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(self.count > 0, self.total / np.maximum(self.count, 1), np.nan)
        return z, self.count


class SequenceRounds:
    """Coordinator rounds by `beacon_seq` (see the module docstring), each node's counter mapped
    to the formation's round numbers through an offset of its own.

    `beacon_seq` is per mobile node (SPEC §3): the nodes of a formation count in step only while
    none of them has rebooted since they were powered up together. So a node's seq plus its
    offset is the formation's round number, and time re-anchors the offset: a batch of a node
    that the open round lacks, within ROUND_SPREAD_NS of that round's first batch, belongs to it
    whatever its counter says (a node's first batch, a counter that jumped, wrapped or restarted
    while the others did not: counted in `sequence_restarts` unless it is the node's first); a
    batch further from it is not of it whatever its counter says, so a counter mapped wrong
    (by a forged batch, say) is mapped right again by the next round. Sequence numbers order
    the rest: a newer one starts the next round; an older or equal one at a later time is a
    counter that restarted and starts a new round too; an older one at an earlier time is late.

    Except that a batch stamped more than ROUND_SPREAD_NS before the open round's first batch
    and after the last closed round (newer in sequence and in time), whatever its number, says
    that the open round is ahead of the stream (its first batch was stamped ahead: a forgery or
    a clock fault): the open round is dropped, its readings counted late, and the batch starts a
    new one; one such batch cannot hold back the genuine rounds after it until real time reaches
    its own. The same holds for a round already closed (by the idle timeout, before the next
    batch came) that is stamped ahead of a batch coming after the round before it: the batch
    starts a new round, and the tracker undoes the update the round ahead made, if any
    (shared/tracking/formation.FormationTracker). All of it is a function of message time and
    order, the same live and offline."""

    def __init__(self, M: int, N: int) -> None:
        self.M, self.N = M, N
        self.counters = RoundCounters()
        self._open: _Accumulator | None = None
        self._seq: int | None = None
        self._open_t = 0
        """The batch time of the open round's first batch."""
        self._offset: dict[int, int] = {}
        """Node → what its seq is added to for the formation's round number (mod 2^16)."""
        self._closed: tuple[int, int, int] | None = None
        """(round number, first batch time, latest batch time) of the last round closed."""
        self._previous: tuple[int, int, int] | None = None
        """The same of the round closed before it."""

    @property
    def is_open(self) -> bool:
        return self._open is not None

    def add(self, node: int, seq: int, rn: NDArray[np.int64], rss: Array | list[float],
            t_ns: int | NDArray[np.int64], batch_t_ns: int, layout: Layout = Layout.REPEATS
            ) -> list[Round]:
        """Take one batch of `node` with its counter at `seq` (readings `rn` of that Layout,
        `rss` taken at `t_ns`, one time or one each); the rounds it closed."""
        seq %= SEQ_MODULUS
        offset = self._offset.get(node)
        r = (seq + offset) % SEQ_MODULUS if offset else seq
        out: list[Round] = []
        acc = self._open
        if acc is not None:
            near = -ROUND_SPREAD_NS <= batch_t_ns - self._open_t <= ROUND_SPREAD_NS
            if r != self._seq or not near:
                if (batch_t_ns < self._open_t - ROUND_SPREAD_NS
                        and _after(r, batch_t_ns, self._closed)):
                    # After the last closed round, stamped before the open one: whatever the
                    # sequence says, the open round is ahead of the stream.
                    self.counters.late += acc.n
                    self.counters.sequence_restarts += 1
                    self._open = self._seq = None
                    acc = None
                elif near and node not in acc.nodes:
                    # Time says the open round, the node's counter another: re-anchor it.
                    self.counters.sequence_restarts += offset is not None
                    r = self._seq
                    offset = self._offset[node] = (r - seq) % SEQ_MODULUS
                else:
                    if seq_newer(r, self._seq):
                        out += self.close()
                    elif batch_t_ns > acc.t_max:  # a restart: counted below
                        out += self.close()
                    else:
                        self.counters.late += len(rn)
                        return out
                    acc = None
        if acc is None:
            closed = self._closed
            if closed is not None and not seq_newer(r, closed[0]):
                # (With no round before the closed one, nothing tells which of the two is
                # ahead: the batch is late.)
                previous = self._previous
                if batch_t_ns <= closed[2] and not (batch_t_ns < closed[1] - ROUND_SPREAD_NS
                                                    and previous is not None
                                                    and _after(r, batch_t_ns, previous)):
                    self.counters.late += len(rn)
                    return out
                # A counter that restarted, or a closed round ahead of the stream (as above).
                self.counters.sequence_restarts += 1
            elif closed is not None and (r - closed[0]) % SEQ_MODULUS != 1:  # a gap
                self._count_missing(r, batch_t_ns)
            acc = self._open = _Accumulator(self.M, self.N)
            self._seq = r
            self._open_t = batch_t_ns
        if offset is None:
            self._offset[node] = 0
        acc.add(node, rn, rss, t_ns, self.counters, layout)
        if batch_t_ns > acc.t_max:
            acc.t_max = batch_t_ns
        if len(acc.nodes) == self.M:
            out += self.close()
        return out

    def _count_missing(self, seq: int, t_ns: int) -> None:
        """Count the rounds between the last closed one and round `seq` (newer) at t_ns as
        missing, if that many fit in the time between them: rounds lost on the way (a link
        down, Zenoh dropping puts towards a slow subscriber) are not silent."""
        closed_seq, _, closed_t_ns = self._closed
        skipped = (seq - closed_seq) % SEQ_MODULUS - 1
        if skipped > 0 and t_ns - closed_t_ns >= skipped * MIN_ROUND_PERIOD_NS:
            self.counters.missing_rounds += skipped

    def close(self) -> list[Round]:
        """Close the open round, however incomplete."""
        acc = self._open
        if acc is None:
            return []
        complete = len(acc.nodes) == self.M
        self.counters.partial_rounds += not complete
        self._previous = self._closed
        self._closed = (self._seq, self._open_t, acc.t_max)
        self._open = self._seq = None
        return [Round(acc.mean_time(), self._closed[0], *acc.result(), complete)]


def _after(r: int, t_ns: int, closed: tuple[int, int, int] | None) -> bool:
    """Whether round number `r` at batch time `t_ns` comes after the `closed` round in both
    sequence and time (True when there is none)."""
    return closed is None or (seq_newer(r, closed[0]) and t_ns > closed[2])


@dataclass
class _Window:
    acc: _Accumulator
    index: int


class WindowRounds:
    """Fixed windows of message time per formation (see the module docstring)."""

    def __init__(self, M: int, N: int, width_ns: int = DEFAULT_WINDOW_NS,
                 lateness_ns: int = DEFAULT_LATENESS_NS) -> None:
        if width_ns <= 0 or lateness_ns < 0:
            raise ValueError(f"need width_ns > 0 and lateness_ns >= 0, got {width_ns}, "
                             f"{lateness_ns}")
        self.M, self.N = M, N
        self.width_ns, self.lateness_ns = int(width_ns), int(lateness_ns)
        self.counters = RoundCounters()
        self._windows: dict[int, _Accumulator] = {}
        self._closed_below: int | None = None
        """Windows with an index below this are closed."""
        self.clock_ns: int | None = None
        """The newest reading time seen."""

    @property
    def is_open(self) -> bool:
        return bool(self._windows)

    def add(self, node: int, rn: NDArray[np.int64], rss: Array, t_ns: NDArray[np.int64]
            ) -> list[Round]:
        if not len(rn):
            return []
        index = t_ns // self.width_ns
        late = np.zeros(len(rn), dtype=bool)
        if self._closed_below is not None:
            late = index < self._closed_below
            self.counters.late += int(np.count_nonzero(late))
        for k in np.unique(index[~late]):
            take = (index == k) & ~late
            acc = self._windows.get(int(k))
            if acc is None:
                acc = self._windows[int(k)] = _Accumulator(self.M, self.N)
            acc.add(node, rn[take], rss[take], t_ns[take], self.counters)
        newest = int(t_ns.max())
        self.clock_ns = newest if self.clock_ns is None else max(self.clock_ns, newest)
        # Every window whose end plus the lateness is at or before the clock is complete.
        return self._close_below((self.clock_ns - self.lateness_ns) // self.width_ns)

    def close_until(self, clock_ns: int) -> list[Round]:
        """Close the windows that a reading at `clock_ns` would close (the live fuser's reading
        clock moved on by the wall time since the last reading, when none has come since)."""
        return self._close_below((clock_ns - self.lateness_ns) // self.width_ns)

    def close(self) -> list[Round]:
        """Close every open window."""
        if not self._windows:
            return []
        return self._close_below(max(self._windows) + 1)

    def _close_below(self, index: int) -> list[Round]:
        if self._closed_below is None or index > self._closed_below:
            self._closed_below = index
        out = []
        for k in sorted(k for k in self._windows if k < index):
            acc = self._windows.pop(k)
            out.append(Round(acc.mean_time(), None, *acc.result()))
        return out


@dataclass(frozen=True)
class GroupingSettings:
    """Which policy, and the window's parameters."""

    grouping: Grouping = "auto"
    window_ns: int = DEFAULT_WINDOW_NS
    lateness_ns: int = DEFAULT_LATENESS_NS


def choose_grouping(requested: Grouping, has_sequence: bool) -> Literal["sequence", "window"]:
    """The policy for a formation: what was asked for, or — auto — rounds when the data says
    which readings belong together (a `beacon_seq`), else windows."""
    if requested != "auto":
        return requested
    return "sequence" if has_sequence else "window"
