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
it is delivered when its estimate arrived at least once (a second arrival is a duplicate);
lost_fraction = 1 − delivered / offered.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import msgspec
import numpy as np

from cofuse.services.bench.schedule import Schedule

MAX_PROCESSING_P99_MS = 50.0
"""The knee's latency bound: issue 10's acceptance asks for processing p99 <= 50 ms."""


@dataclass(frozen=True)
class Arrival:
    """The consumer's notes as arrays (one entry per estimate received)."""

    formation: np.ndarray  # formation index in the site file
    t_ns: np.ndarray
    received_ns: np.ndarray


class Usage(msgspec.Struct, frozen=True):
    """Each process's CPU seconds over the measured window and its resident memory (MB) when
    the window began and at its peak during it."""

    wall_s: float
    cpu_s: dict[str, float]
    memory_after_warmup_mb: dict[str, float]
    memory_peak_mb: dict[str, float]


@dataclass(frozen=True)
class Latencies:
    offered: int
    delivered: int
    duplicates: int
    latency_ms: np.ndarray
    attitude_wait_ms: np.ndarray
    processing_ms: np.ndarray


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
    consumer_dropped: int
    fuser_inbox_full: int
    """Messages the fusers' inboxes dropped, since they started (warm-up included)."""
    rss_published: int
    rss_received: int
    """RSS batches the generator published and the fusers received (`batches` of their last
    Health), over the whole run: fewer received is loss on the way (Zenoh drops a put whose
    queue is full rather than block the publisher)."""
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


def latencies(schedule: Schedule, window_ns: tuple[int, int], arrival: Arrival) -> Latencies:
    """Offered and delivered rounds of the window, and each delivered round's latency split
    (its first arrival's)."""
    begin, end = window_ns
    offered = schedule.rounds_between(begin, end)
    k = np.asarray(arrival.formation, np.intp)
    t = np.asarray(arrival.t_ns, np.int64)
    received = np.asarray(arrival.received_ns, np.int64)
    known = (k >= 0) & (k < schedule.formations)
    k, t, received = k[known], t[known], received[known]
    r = schedule.round_index(k, t)
    inside = (r >= 0) & (t >= begin) & (t < end)
    k, t, r, received = k[inside], t[inside], r[inside], received[inside]
    by_arrival = np.argsort(received, kind="stable")
    k, t, r, received = k[by_arrival], t[by_arrival], r[by_arrival], received[by_arrival]
    _, first = np.unique(r * schedule.formations + k, return_index=True)
    k, t, received = k[first], t[first], received[first]
    latency = received - t
    wait = schedule.attitude_wait_ns(k, t)
    return Latencies(offered=offered, delivered=len(first), duplicates=int(inside.sum()) - len(first),
                     latency_ms=latency / 1e6, attitude_wait_ms=wait / 1e6,
                     processing_ms=(latency - wait) / 1e6)


def percentile(values: np.ndarray, q: float) -> float:
    """The q-th percentile (NaN for no values)."""
    return float(np.percentile(values, q)) if len(values) else math.nan


def largest(values: np.ndarray) -> float:
    return float(values.max()) if len(values) else math.nan


def summarize(schedule: Schedule, window_ns: tuple[int, int], arrival: Arrival, usage: Usage,
              *, fusers: Sequence[str], routers: int, warmup_s: float, consumer_dropped: int,
              fuser_inbox_full: int, rss_published: int, rss_received: int,
              load_lag_p99_ms: float, load_lag_max_ms: float, load_kept_up: bool) -> PipelineRow:
    """One row of the benchmark; `fusers` names the fuser processes in `usage`."""
    split = latencies(schedule, window_ns, arrival)
    duration_s = (window_ns[1] - window_ns[0]) / 1e9
    fuser_cpu_s = sum(usage.cpu_s[name] for name in fusers)
    growth = max((usage.memory_peak_mb[name] / usage.memory_after_warmup_mb[name] - 1.0
                  for name in fusers), default=math.nan)
    return PipelineRow(
        formations=schedule.formations, rate_hz=schedule.rate_hz,
        imu_rate_hz=schedule.imu_rate_hz, fusers=len(fusers), routers=routers,
        warmup_s=warmup_s, duration_s=duration_s,
        offered_per_s=split.offered / duration_s, delivered_per_s=split.delivered / duration_s,
        lost_fraction=1.0 - split.delivered / split.offered if split.offered else math.nan,
        duplicates=split.duplicates, consumer_dropped=consumer_dropped,
        fuser_inbox_full=fuser_inbox_full, rss_published=rss_published,
        rss_received=rss_received,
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
        load_kept_up=load_kept_up)


def knee(rows: Iterable[PipelineRow], max_processing_p99_ms: float = MAX_PROCESSING_P99_MS
         ) -> int | None:
    """The largest K with nothing lost and processing p99 within the bound; None if none."""
    passing = [row.formations for row in rows
               if row.lost_fraction == 0.0 and row.processing_p99_ms <= max_processing_p99_ms]
    return max(passing, default=None)


def formation_indices(names: Iterable[str], index: Mapping[str, int]) -> np.ndarray:
    """Site-file indices of formation names; -1 for a name not in the site."""
    return np.array([index.get(name, -1) for name in names], dtype=np.intp)
