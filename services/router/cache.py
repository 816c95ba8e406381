"""The router's latest-estimate cache: the newest Estimate of every formation, answered to a query.

A fuser that takes a formation over — another instance left, died or joined, or the fuser itself
was restarted — continues its track from the last estimate published for it instead of starting
from scratch (docs/scaling.md). The estimate that a dead fuser published last lives nowhere but
on the network, so the router keeps it: a subscriber on `cofuse/*/estimate/*` stores each
payload's bytes by key (replacing the previous one), and a queryable on the same key expression
answers `get` with the stored payloads. The official `eclipse/zenoh` router does the same with
its storage manager and a memory volume (configs/zenoh/router.json5); the Python router runs no
plugins (NOTES.md), hence this.

Bounded: at most `capacity` keys (a site's formations); a new key beyond it is not stored and is
counted (`cache_full`); a payload over MAX_ESTIMATE_BYTES is not stored either (`oversized`), so
that no client can make the router hold megabytes per key and hand them to every fuser that
resumes. Payloads are kept as received, unparsed: a consumer decodes (and validates) them.
"""

from __future__ import annotations

import zenoh
from cofuse.shared.service import Counters

KEY = "cofuse/*/estimate/*"
DEFAULT_CAPACITY = 100_000
"""Formations of all sites on one router: a campus has tens of thousands (docs/scaling.md)."""
MAX_ESTIMATE_BYTES = 16 * 1024
"""An Estimate of a 3D formation of 10 nodes is under 1 KiB (a 6x6 covariance and a position per
node); 16 KiB holds formations of over a hundred nodes."""


class EstimateCache:
    """Declares the subscriber and the queryable on `session`; `serve()` answers the queries
    that have arrived (call it from the main loop: replies are Zenoh calls, which Zenoh's
    callbacks must not make)."""

    def __init__(self, session: zenoh.Session, counters: Counters,
                 capacity: int = DEFAULT_CAPACITY) -> None:
        self.counters = counters
        self.capacity = capacity
        self._latest: dict[str, bytes] = {}
        self._subscriber = session.declare_subscriber(KEY, self._store)
        self._queryable = session.declare_queryable(KEY, zenoh.handlers.FifoChannel(1024),
                                                    complete=True)

    def _store(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(sample.payload) > MAX_ESTIMATE_BYTES:
            self.counters.drop("oversized", f"an estimate payload over {MAX_ESTIMATE_BYTES} "
                                            f"bytes on {key}")
        elif key in self._latest or len(self._latest) < self.capacity:
            self._latest[key] = sample.payload.to_bytes()
        else:
            self.counters.drop("cache_full", f"more than {self.capacity} estimate keys")

    def serve(self) -> int:
        """Answer every pending query; the number answered."""
        answered = 0
        while (query := self._queryable.try_recv()) is not None:
            selector = zenoh.KeyExpr(str(query.key_expr))
            with query:
                for key, payload in list(self._latest.items()):
                    if selector.intersects(zenoh.KeyExpr(key)):
                        query.reply(key, payload)
            answered += 1
        self.counters.set("cached_estimates", len(self._latest))
        return answered
