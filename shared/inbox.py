"""A service's inbox: what its Zenoh callbacks hand to its main loop, bounded and measured.

Zenoh runs subscription callbacks on its own threads, and they must not block or do work (see
shared/service.py), so each callback only `offer`s the sample's payload bytes (never the Zenoh
`Sample`, which holds the receive buffer: 10 000 queued Samples hold about 200 MB, their bytes
about 2 MB). The main loop `get`s or `take`s them. The inbox is bounded twice, by a number of
items and by payload bytes, and drops — never blocks — what does not fit: a full inbox counts
`reason` (default `inbox_full`); a single item larger than the whole byte budget counts
`oversized_input` whatever the queue holds; with `max_payload_bytes`, `offer_payload` drops a
larger sample as `oversized` before its bytes are copied out of Zenoh's buffer. Drops go through Counters.drop, so the first of each
kind is logged.

It keeps each item's enqueue time (monotonic), so it knows not only its depth but how long its
oldest item has waited: a service falling behind shows a growing queue age in its Health long
before the first drop. `gauges()` gives the levels ServiceRuntime publishes in Health.gauges
(documented in docs/wire.md):

    {name}_depth         items queued now
    {name}_bytes         payload bytes queued now
    {name}_oldest_age_s  seconds the oldest queued item has waited (0 when empty)
    {name}_max_wait_s    the longest any item waited since the previous gauges() call (items
                         taken since, and the oldest still queued): a burst between two
                         Health messages shows here even when the queue is empty again
    {name}_capacity      the item limit;  {name}_max_bytes: the byte limit

`BatchInbox` is the same queue, with the same limits, drops and gauges, for a main loop that
fills it itself, in batches: the fuser drains its Zenoh FIFO channels every pass (no Python runs
on Zenoh's threads) and queues what it drained there. One thread, so no lock; one entry, one
clock reading and one bound check per batch, not per item (at 12 000 messages a second, the
per-item lock, clock and deque of an `Inbox` cost the fuser more than the copy of the payloads).
An item's wait is measured from when its batch was queued.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from itertools import repeat
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:
    from cofuse.shared.service import Counters

T = TypeVar("T")

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""64 MiB: about 200 000 RSS batches of 300 B, far more than any service holds while it keeps
up, and a bound on what an overloaded one holds."""


class _Bounded:
    """The limits, drops and gauges that Inbox and BatchInbox share."""

    def __init__(self, counters: Counters, capacity: int, max_bytes: int, name: str,
                 reason: str, clock: Callable[[], float]) -> None:
        if capacity < 1 or max_bytes < 1:
            raise ValueError(f"an inbox needs capacity >= 1 and max_bytes >= 1, got {capacity}, "
                             f"{max_bytes}")
        self.counters = counters
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.name = name
        self.reason = reason
        self._clock = clock
        self._bytes = 0
        self._max_wait = 0.0

    @property
    def bytes(self) -> int:
        return self._bytes

    def _levels(self, depth: int, oldest: float) -> dict[str, float]:
        """The gauges (module docstring) at `depth` items and the oldest's age; starts a new
        `max_wait_s` period."""
        levels = {"depth": depth, "bytes": self._bytes, "oldest_age_s": oldest,
                  "max_wait_s": max(self._max_wait, oldest), "capacity": self.capacity,
                  "max_bytes": self.max_bytes}
        self._max_wait = 0.0
        return {f"{self.name}_{key}": float(value) for key, value in levels.items()}

    def _drop_oversized(self, nbytes: int) -> None:
        self.counters.drop("oversized_input", f"a {nbytes}-byte input is larger than the "
                                              f"{self.name}'s whole budget of {self.max_bytes}")

    def _drop_full(self, n: int = 1) -> None:
        self.counters.drop(self.reason, f"the service is not keeping up with its input "
                                        f"({self.name} at its limit of {self.capacity} "
                                        f"items or {self.max_bytes} bytes)", n=n)


class Inbox(_Bounded, Generic[T]):
    """A FIFO of (enqueue time, item, payload bytes) with an item and a byte limit. Thread-safe:
    any number of callback threads offer, one main loop takes."""

    def __init__(self, counters: Counters, capacity: int, max_bytes: int = DEFAULT_MAX_BYTES, *,
                 name: str = "inbox", reason: str = "inbox_full",
                 max_payload_bytes: int | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(counters, capacity, max_bytes, name, reason, clock)
        self.max_payload_bytes = max_payload_bytes
        """The largest sample `offer_payload` takes (None: any that fits the byte budget)."""
        self._items: deque[tuple[float, T, int]] = deque()
        self._ready = threading.Condition(threading.Lock())

    def offer(self, item: T, nbytes: int = 0) -> bool:
        """Queue `item` carrying `nbytes` of payload, or drop it (counted) if it does not fit;
        never blocks. True if queued."""
        if nbytes > self.max_bytes:
            self._drop_oversized(nbytes)
            return False
        with self._ready:
            fits = len(self._items) < self.capacity and self._bytes + nbytes <= self.max_bytes
            if fits:
                self._items.append((self._clock(), item, nbytes))
                self._bytes += nbytes
                self._ready.notify()
        if not fits:
            self._drop_full()
        return fits

    def offer_payload(self, tag: object, sample) -> bool:
        """Queue `(tag, payload bytes)` of a Zenoh sample (the bytes, not the Sample), unless
        it is over `max_payload_bytes` (dropped, counted as `oversized`, never copied)."""
        size = len(sample.payload)
        if self.max_payload_bytes is not None and size > self.max_payload_bytes:
            self.counters.drop("oversized", f"a {size}-byte payload; the {self.name}'s limit "
                                            f"is {self.max_payload_bytes}")
            return False
        data = sample.payload.to_bytes()
        return self.offer((tag, data), len(data))

    def get(self, timeout: float | None = None) -> T:
        """The oldest item, waiting up to `timeout` seconds (None: for ever); queue.Empty if
        none came."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._items, timeout):
                raise queue.Empty
            return self._pop()

    def get_nowait(self) -> T:
        with self._ready:
            if not self._items:
                raise queue.Empty
            return self._pop()

    def take(self, limit: int, timeout: float = 0.0) -> list[T]:
        """Up to `limit` items, oldest first, waiting up to `timeout` seconds for the first: a
        main loop then pays its per-pass work once per burst, not once per item."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._items, timeout):
                return []
            return [self._pop() for _ in range(min(limit, len(self._items)))]

    def _pop(self) -> T:
        queued_at, item, nbytes = self._items.popleft()
        self._bytes -= nbytes
        self._max_wait = max(self._max_wait, self._clock() - queued_at)
        return item

    def __len__(self) -> int:
        return len(self._items)

    def oldest_age(self) -> float:
        """Seconds the oldest queued item has waited; 0 when the inbox is empty."""
        with self._ready:
            return self._clock() - self._items[0][0] if self._items else 0.0

    def gauges(self) -> dict[str, float]:
        """The inbox's levels (module docstring); starts a new `max_wait_s` period."""
        with self._ready:
            oldest = self._clock() - self._items[0][0] if self._items else 0.0
            return self._levels(len(self._items), oldest)


class BatchInbox(_Bounded, Generic[T]):
    """A FIFO of (tag, payload bytes) items queued in tagged batches by the one thread that
    also takes them (module docstring): an `Inbox`'s limits, drops and gauges without its lock
    and per-item bookkeeping."""

    def __init__(self, counters: Counters, capacity: int, max_bytes: int = DEFAULT_MAX_BYTES, *,
                 name: str = "inbox", reason: str = "inbox_full",
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(counters, capacity, max_bytes, name, reason, clock)
        self._batches: deque[list] = deque()
        """[queued at, tag, payloads, index of the first not yet taken] of each batch."""
        self._count = 0

    def offer(self, tag: T, payloads: Sequence[bytes]) -> int:
        """Queue each of `payloads` as (tag, payload), in order, as far as each fits; drop (and
        count, as `Inbox.offer` does) each that does not. How many were queued."""
        if not payloads:
            return 0
        nbytes = sum(map(len, payloads))
        if self._count + len(payloads) > self.capacity or self._bytes + nbytes > self.max_bytes:
            payloads = self._fitting(payloads)  # the rare full queue: item by item
            if not payloads:
                return 0
            nbytes = sum(map(len, payloads))
        self._batches.append([self._clock(), tag, payloads, 0])
        self._count += len(payloads)
        self._bytes += nbytes
        return len(payloads)

    def _fitting(self, payloads: Sequence[bytes]) -> list[bytes]:
        # An overloaded service comes here every pass with thousands of payloads: the drops
        # are counted once per call, not under the counters' lock once per payload.
        kept: list[bytes] = []
        count, nbytes = self._count, self._bytes
        full = 0
        for payload in payloads:
            size = len(payload)
            if size > self.max_bytes:
                self._drop_oversized(size)
            elif count < self.capacity and nbytes + size <= self.max_bytes:
                kept.append(payload)
                count += 1
                nbytes += size
            else:
                full += 1
        if full:
            self._drop_full(full)
        return kept

    def take(self, limit: int) -> list[tuple[T, bytes]]:
        """Up to `limit` (tag, payload) items, oldest first."""
        items: list[tuple[T, bytes]] = []
        batches = self._batches
        if not batches:
            return items
        now = self._clock()
        while batches and len(items) < limit:
            batch = batches[0]
            queued_at, tag, payloads, first = batch
            end = min(len(payloads), first + limit - len(items))
            part = payloads[first:end] if first or end < len(payloads) else payloads
            items.extend(zip(repeat(tag), part))
            self._count -= len(part)
            self._bytes -= sum(map(len, part))
            self._max_wait = max(self._max_wait, now - queued_at)
            if end == len(payloads):
                batches.popleft()
            else:
                batch[3] = end
        return items

    def __len__(self) -> int:
        return self._count

    def oldest_age(self) -> float:
        """Seconds the oldest queued item has waited; 0 when the inbox is empty."""
        return self._clock() - self._batches[0][0] if self._batches else 0.0

    def gauges(self) -> dict[str, float]:
        """The inbox's levels (module docstring); starts a new `max_wait_s` period."""
        return self._levels(self._count, self.oldest_age())

