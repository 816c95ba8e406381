"""The pipeline benchmark's figures from what its processes recorded: no processes, no clocks.

An estimate's latency is its arrival at the consumer minus its `t_ns`, the reading time of its
beacon round on the load generator's wall clock (same machine). It has two parts:

- the **attitude wait**: the fuser holds a round until every node of the formation has reported
  an attitude sample at or after the round's time (shared/tracking/assembler.py), so however fast the
  pipeline, the estimate cannot leave before the last of those samples is read. The load
  generator's schedule says when that is (services/bench/schedule.py);
- the **processing**: the rest — the last attitude sample's and the batches' way to the fuser,
  its queue, the fusion, and the estimate's way to the consumer (and any lag of the generator
  behind its schedule, reported on its own).

Only rounds read inside the measured window (after the warm-up) count. Each is offered once;
it is delivered when an estimate of it that used all its readings arrived (a second arrival is a
duplicate); lost_fraction = 1 − delivered / offered. An estimate with fewer readings than its
round had (one node's batch lost on the way or in the fuser's inbox, the round closed without
it) does not deliver the round: it is counted as `incomplete_rounds`, and the round as lost.

Where rounds were lost is told by the messages: those the generator published, those the fusers
took from their inboxes, dropped from them and still held in them at their last Health; what is
left never reached a fuser (`lost_on_the_way`: Zenoh drops a put whose queue towards a slow
subscriber is full rather than block the publisher, and nothing counts it). Likewise for the
estimates between the fusers and the consumer.

The fusers' Health over the run (every one the consumer received) shows what an operator would
have seen: the age of the oldest queued message (shared/inbox.py's gauges), the latency to
publication (p99 over the last Health period) and, for a fuser that dropped, those levels in
the Health messages before its first drop.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import msgspec
import numpy as np

from cofuse.services.bench.schedule import Schedule

if TYPE_CHECKING:
    from cofuse.services.bench.consumer import HealthNote

MAX_PROCESSING_P99_MS = 50.0
"""The knee's latency bound: issue 10's acceptance asks for processing p99 <= 50 ms."""

# What a fuser's Health carries (docs/wire.md, services/fuse/).
TAKEN = ("batches", "attitude_samples")
"""Counters of the RSS batches and attitude samples the fuser took from its inbox."""
ESTIMATES = "estimates"
"""Counter of the estimates the fuser published."""
INBOX_DROPS = ("inbox_full", "oversized_input", "oversized")
"""Counters of messages that reached the fuser and were dropped before it took them: its inbox
full, a payload over the inbox's byte budget or over the fuser's own size limit."""
DEPTH, OLDEST_AGE, MAX_WAIT = "inbox_depth", "inbox_oldest_age_s", "inbox_max_wait_s"
LATENCY_P99 = "latency_p99_ms"
BEFORE_DROP = 5
"""How many Health messages before a fuser's first drop the row keeps: enough to see the queue
age grow, at one Health a second."""


@dataclass(frozen=True)
class Arrival:
    """The consumer's notes as arrays (one entry per estimate received)."""

    formation: np.ndarray  # formation index in the site file
    t_ns: np.ndarray
    received_ns: np.ndarray
    readings: np.ndarray  # readings of the estimate's update (used + rejected)


class Usage(msgspec.Struct, frozen=True):
    """Each process's CPU seconds over the measured window and its resident memory (MB) when
    the window began and at its peak from then until the load generator ended."""

    wall_s: float
    cpu_s: dict[str, float]
    memory_after_warmup_mb: dict[str, float]
    memory_peak_mb: dict[str, float]


@dataclass(frozen=True)
class Latencies:
    offered: int
    delivered: int
    incomplete: int
    duplicates: int
    first_lost_ns: int | None
    """The reading time of the window's first round not delivered; None if none was lost."""
    latency_ms: np.ndarray
    attitude_wait_ms: np.ndarray
    processing_ms: np.ndarray


class HealthLevel(msgspec.Struct, frozen=True):
    """What one Health of a fuser showed: `t_s` is its time from the measured window's start
    (negative: in the warm-up); `dropped` its INBOX_DROPS since the fuser started."""

    t_s: float
    depth: float
    oldest_age_s: float
    max_wait_s: float
    latency_p99_ms: float
    dropped: int


class FuserHealth(msgspec.Struct, frozen=True):
    """One fuser's Health over the run. The peaks are of its Health messages published in the
    measured window (after it, rounds whose attitude never comes are released late by the
    fuser's wall-clock rule, which says nothing about load). The counts of messages (`batches` to `queued_at_end`) are from the Health it
    published as it stopped, when there is one (all it received by then); `estimates` is from
    the last Health the consumer saw, so that it compares with the estimates the consumer got."""

    healths: int
    queue_age_peak_s: float
    depth_peak: float
    latency_p99_peak_ms: float
    batches: int
    attitude_samples: int
    estimates: int
    dropped: int
    queued_at_end: int
    first_drop_s: float | None
    """The time of its first Health that counted a drop (the drop came after the Health before)."""
    before_drop: list[HealthLevel]
    """Up to BEFORE_DROP of its Health messages before that one, oldest first."""
    before_loss: list[HealthLevel]
    """Up to BEFORE_DROP of its Health messages published before the run's first lost round
    was read (however it was lost: on the way, in an inbox, late), oldest first."""


class PipelineRow(msgspec.Struct, frozen=True):
    formations: int
    rate_hz: float
    imu_rate_hz: float
    fusers: int
    routers: int
    warmup_s: float
    duration_s: float
    offered_per_s: float
    delivered_per_s: float
    lost_fraction: float
    duplicates: int
    incomplete_rounds: int
    """Rounds of the window whose only estimates used fewer readings than the round had (a
    node's batch lost): not delivered, counted in lost_fraction."""
    consumer_dropped: int
    fuser_inbox_full: int
    """Messages that reached the fusers and were dropped before being fused (INBOX_DROPS of
    their last Health), since they started (warm-up included)."""
    rss_published: int
    rss_received: int
    """RSS batches the generator published and the fusers took from their inboxes (`batches`
    of the Health each published as it stopped, see FuserHealth), over the whole run."""
    attitude_published: int
    attitude_received: int
    fuser_queued_at_end: int
    """Messages still in the fusers' inboxes at their last Health (received, not yet taken;
    0 from a fuser's Health at its stop, which drains its inbox)."""
    lost_on_the_way: int
    """Messages published (RSS and attitude) that never reached a fuser by its stop: published
    − taken − dropped − still queued. Negative only if a formation was subscribed by two fusers
    at once."""
    estimates_published: int
    """Estimates the fusers published (`estimates` of their last Health), over the whole run."""
    estimates_received: int
    """Estimates the consumer noted, over the whole run (the window's and the others)."""
    estimates_lost_on_the_way: int
    """At least this many estimates the fusers published never reached the consumer: published
    − noted − dropped by the consumer's inbox, or 0 (a fuser publishing after its last Health the
    consumer saw makes it a lower bound)."""
    queue_age_peak_s: float
    """The longest any message waited in a fuser's inbox (`inbox_max_wait_s`) by the fusers'
    Health published in the measured window."""
    fuser_latency_p99_peak_ms: float
    """The largest publication latency p99 in the same Health messages."""
    first_drop_s: float | None
    """When the first fuser to drop showed its first drop: that Health's time from the window's
    start (negative: in the warm-up); None when no fuser dropped."""
    queue_age_before_drop_s: float | None
    latency_p99_before_drop_ms: float | None
    """The oldest queued message's age and the latency p99 in that fuser's last Health before
    its first drop: the warning an operator had (None without a drop or a Health before it)."""
    first_loss_s: float | None
    """The reading time of the window's first lost round, from the window's start; None when
    nothing was lost. Loss on the way shows in no drop counter, only here."""
    queue_age_before_loss_s: float | None
    latency_p99_before_loss_ms: float | None
    """The largest oldest-queued age and latency p99 in the fusers' last Health messages
    published before that round was read (None without a loss or a Health before it)."""
    fuser_health: dict[str, FuserHealth]
    """Per fuser process: what its Health showed over the run."""
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    attitude_wait_p50_ms: float
    attitude_wait_p99_ms: float
    processing_p50_ms: float
    processing_p99_ms: float
    processing_max_ms: float
    cpu_fraction: dict[str, float]
    """CPU seconds per second of the measured window, per process (1.0 = one core)."""
    memory_after_warmup_mb: dict[str, float]
    memory_peak_mb: dict[str, float]
    fuser_memory_growth: float
    """The largest fuser's peak over its memory after the warm-up, minus 1 (0.2 = 20 % more)."""
    fuser_us_per_update: float
    """Every fuser's CPU time over the window divided by the estimates delivered from it."""
    load_lag_p99_ms: float
    load_lag_max_ms: float
    load_kept_up: bool
    transport_only: bool = False
    """The fusers were relays that fuse nothing (`--transport-only`, services/bench/relay.py)."""


def latencies(schedule: Schedule, window_ns: tuple[int, int], arrival: Arrival,
              readings_per_round: int) -> Latencies:
    """Offered, delivered and incomplete rounds of the window, and each delivered round's
    latency split (its first complete estimate's). A round has `readings_per_round` readings."""
    begin, end = window_ns
    k = np.asarray(arrival.formation, np.intp)
    t = np.asarray(arrival.t_ns, np.int64)
    received = np.asarray(arrival.received_ns, np.int64)
    readings = np.asarray(arrival.readings, np.int64)
    known = (k >= 0) & (k < schedule.formations)
    k, t, received, readings = k[known], t[known], received[known], readings[known]
    r = schedule.round_index(k, t)
    inside = (r >= 0) & (t >= begin) & (t < end)
    k, t, received, readings = k[inside], t[inside], received[inside], readings[inside]
    rounds = r[inside] * schedule.formations + k
    arrived = len(np.unique(rounds))
    # A track's first estimate may pool several rounds' readings: at least a round's is whole.
    complete = readings >= readings_per_round
    k, t, rounds, received = k[complete], t[complete], rounds[complete], received[complete]
    by_arrival = np.argsort(received, kind="stable")
    k, t, rounds, received = k[by_arrival], t[by_arrival], rounds[by_arrival], received[by_arrival]
    _, first = np.unique(rounds, return_index=True)
    offered_k, offered_r = schedule.rounds_in(begin, end)
    lost = ~np.isin(offered_r * schedule.formations + offered_k, rounds[first])
    first_lost = (int(schedule.round_time_ns(offered_k[lost], offered_r[lost]).min())
                  if lost.any() else None)
    k, t, received = k[first], t[first], received[first]
    latency = received - t
    wait = schedule.attitude_wait_ns(k, t)
    return Latencies(offered=len(offered_k), delivered=len(first),
                     incomplete=arrived - len(first), duplicates=int(inside.sum()) - arrived,
                     first_lost_ns=first_lost,
                     latency_ms=latency / 1e6, attitude_wait_ms=wait / 1e6,
                     processing_ms=(latency - wait) / 1e6)


def level(note: HealthNote, name: str) -> float:
    """A level a Health shows, from its gauges (shared/inbox.py's), else from its counters,
    where the fuser reports its latency today (docs/wire.md); NaN if it shows none."""
    if name in note.gauges:
        return note.gauges[name]
    return float(note.counters.get(name, math.nan))


def _peak(values: Iterable[float]) -> float:
    return max((v for v in values if not math.isnan(v)), default=math.nan)


def fuser_health(notes: Iterable[HealthNote], window_ns: tuple[int, int],
                 first_lost_ns: int | None = None,
                 final: Mapping[str, HealthNote] | None = None) -> dict[str, FuserHealth]:
    """Each fuser's Health messages (any order, as the consumer saw them) summarised, by
    process; `window_ns` is the measured window, `first_lost_ns` the first lost round's
    reading time (if any), `final` the Health each fuser published as it stopped (if known)."""
    final = final or {}
    by_process: dict[str, list[HealthNote]] = {process: [] for process in final}
    for note in notes:
        by_process.setdefault(note.process, []).append(note)
    return {process: _one_fuser(sorted(series, key=lambda note: note.t_ns) or [final[process]],
                                window_ns, first_lost_ns, final.get(process))
            for process, series in by_process.items()}


def _one_fuser(series: list[HealthNote], window_ns: tuple[int, int], first_lost_ns: int | None,
               final: HealthNote | None) -> FuserHealth:
    begin, end = window_ns
    levels = [HealthLevel(t_s=(note.t_ns - begin) / 1e9, depth=level(note, DEPTH),
                          oldest_age_s=level(note, OLDEST_AGE), max_wait_s=level(note, MAX_WAIT),
                          latency_p99_ms=level(note, LATENCY_P99),
                          dropped=sum(note.counters.get(name, 0) for name in INBOX_DROPS))
              for note in series]
    measured = [h for note, h in zip(series, levels) if begin <= note.t_ns <= end]
    first = next((i for i, health in enumerate(levels) if health.dropped > 0), None)
    before_loss = ([] if first_lost_ns is None else
                   [h for note, h in zip(series, levels) if note.t_ns < first_lost_ns])
    last = series[-1] if final is None else final
    return FuserHealth(
        healths=len(levels), queue_age_peak_s=_peak(h.max_wait_s for h in measured),
        depth_peak=_peak(h.depth for h in measured),
        latency_p99_peak_ms=_peak(h.latency_p99_ms for h in measured),
        batches=last.counters.get(TAKEN[0], 0), attitude_samples=last.counters.get(TAKEN[1], 0),
        estimates=series[-1].counters.get(ESTIMATES, 0),
        dropped=sum(last.counters.get(name, 0) for name in INBOX_DROPS),
        queued_at_end=round(np.nan_to_num(level(last, DEPTH))),
        first_drop_s=None if first is None else levels[first].t_s,
        before_drop=[] if first is None else levels[max(0, first - BEFORE_DROP):first],
        before_loss=before_loss[-BEFORE_DROP:])


def percentile(values: np.ndarray, q: float) -> float:
    """The q-th percentile (NaN for no values)."""
    return float(np.percentile(values, q)) if len(values) else math.nan


def largest(values: np.ndarray) -> float:
    return float(values.max()) if len(values) else math.nan


def summarize(schedule: Schedule, window_ns: tuple[int, int], arrival: Arrival, usage: Usage,
              health: Iterable[HealthNote], final_health: Mapping[str, HealthNote], *,
              fusers: Sequence[str], routers: int,
              warmup_s: float, readings_per_round: int, consumer_dropped: int,
              rss_published: int, attitude_published: int, load_lag_p99_ms: float,
              load_lag_max_ms: float, load_kept_up: bool,
              transport_only: bool = False) -> PipelineRow:
    """One row of the benchmark; `fusers` names the fuser processes in `usage` and `health`,
    `final_health` has the Health each published as it stopped (see FuserHealth)."""
    split = latencies(schedule, window_ns, arrival, readings_per_round)
    duration_s = (window_ns[1] - window_ns[0]) / 1e9
    fuser_cpu_s = sum(usage.cpu_s[name] for name in fusers)
    growth = max((usage.memory_peak_mb[name] / usage.memory_after_warmup_mb[name] - 1.0
                  for name in fusers), default=math.nan)
    summaries = fuser_health(health, window_ns, split.first_lost_ns, final_health)
    healths = {name: h for name, h in summaries.items() if name in fusers}
    shown = healths.values()
    rss_received = sum(h.batches for h in shown)
    attitude_received = sum(h.attitude_samples for h in shown)
    dropped = sum(h.dropped for h in shown)
    queued = sum(h.queued_at_end for h in shown)
    estimates = sum(h.estimates for h in shown)
    first = min((h for h in shown if h.first_drop_s is not None),
                key=lambda h: h.first_drop_s, default=None)
    warning = first.before_drop[-1] if first is not None and first.before_drop else None
    before_loss = [h.before_loss[-1] for h in shown if h.before_loss]
    return PipelineRow(
        formations=schedule.formations, rate_hz=schedule.rate_hz,
        imu_rate_hz=schedule.imu_rate_hz, fusers=len(fusers), routers=routers,
        warmup_s=warmup_s, duration_s=duration_s,
        offered_per_s=split.offered / duration_s, delivered_per_s=split.delivered / duration_s,
        lost_fraction=1.0 - split.delivered / split.offered if split.offered else math.nan,
        duplicates=split.duplicates, incomplete_rounds=split.incomplete,
        consumer_dropped=consumer_dropped, fuser_inbox_full=dropped,
        rss_published=rss_published, rss_received=rss_received,
        attitude_published=attitude_published, attitude_received=attitude_received,
        fuser_queued_at_end=queued,
        lost_on_the_way=(rss_published + attitude_published - rss_received - attitude_received
                         - dropped - queued),
        estimates_published=estimates, estimates_received=len(arrival.t_ns),
        estimates_lost_on_the_way=max(0, estimates - len(arrival.t_ns) - consumer_dropped),
        queue_age_peak_s=_peak(h.queue_age_peak_s for h in shown),
        fuser_latency_p99_peak_ms=_peak(h.latency_p99_peak_ms for h in shown),
        first_drop_s=None if first is None else first.first_drop_s,
        queue_age_before_drop_s=None if warning is None else warning.oldest_age_s,
        latency_p99_before_drop_ms=None if warning is None else warning.latency_p99_ms,
        first_loss_s=(None if split.first_lost_ns is None
                      else (split.first_lost_ns - window_ns[0]) / 1e9),
        queue_age_before_loss_s=_peak(h.oldest_age_s for h in before_loss) if before_loss else None,
        latency_p99_before_loss_ms=(_peak(h.latency_p99_ms for h in before_loss)
                                    if before_loss else None),
        fuser_health=healths,
        latency_p50_ms=percentile(split.latency_ms, 50),
        latency_p99_ms=percentile(split.latency_ms, 99),
        latency_max_ms=largest(split.latency_ms),
        attitude_wait_p50_ms=percentile(split.attitude_wait_ms, 50),
        attitude_wait_p99_ms=percentile(split.attitude_wait_ms, 99),
        processing_p50_ms=percentile(split.processing_ms, 50),
        processing_p99_ms=percentile(split.processing_ms, 99),
        processing_max_ms=largest(split.processing_ms),
        cpu_fraction={name: cpu / usage.wall_s for name, cpu in usage.cpu_s.items()},
        memory_after_warmup_mb=usage.memory_after_warmup_mb,
        memory_peak_mb=usage.memory_peak_mb, fuser_memory_growth=growth,
        fuser_us_per_update=fuser_cpu_s / split.delivered * 1e6 if split.delivered else math.nan,
        load_lag_p99_ms=load_lag_p99_ms, load_lag_max_ms=load_lag_max_ms,
        load_kept_up=load_kept_up, transport_only=transport_only)


def knee(rows: Iterable[PipelineRow], max_processing_p99_ms: float = MAX_PROCESSING_P99_MS
         ) -> int | None:
    """The largest K with nothing lost and processing p99 within the bound; None if none."""
    passing = [row.formations for row in rows
               if row.lost_fraction == 0.0 and row.processing_p99_ms <= max_processing_p99_ms]
    return max(passing, default=None)


def formation_indices(names: Iterable[str], index: Mapping[str, int]) -> np.ndarray:
    """Site-file indices of formation names; -1 for a name not in the site."""
    return np.array([index.get(name, -1) for name in names], dtype=np.intp)
