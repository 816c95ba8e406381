"""How a fuser receives: FIFO-channel subscriptions to RSS batches and attitude, drained by the main
loop into a BatchInbox as payload bytes, a batch per kind and pass.

Zenoh's receive threads put samples into the channels without running Python, so they never wait
for the GIL, which the fuser's main loop holds most of the time (as callbacks they cost the
process more CPU than the fusing). The inbox keeps bytes, not Samples, which hold Zenoh's receive
buffers (10 000 Samples are about 200 MB).

What it subscribes to follows what the fuser owns (`Intake.own`):

- **Every formation of the site** (a fuser alone): one site-wide pair, `rss(site)` and
  `attitude(site)`.
- **A share** (fusers sharing the site, services/fuse/shards.py): a pair per owned formation, so
  the router sends each fuser only its own formations' samples. With the site-wide pair each of
  two fusers received, and skipped by key, the other's half: at 1000 formations that half cost
  each fuser a quarter of a core in Zenoh's receive threads and the router its forwarding
  (docs/scaling.md).

A pair per formation needs one more thing to be cheap. A Zenoh session matches a sample that
arrives under a key string against each of its subscribers in turn (zenoh/src/api/session.rs,
`subscriber_callbacks`), so with a thousand subscriptions every sample cost a thousand key
intersections (two fusers sharing 300 formations took 470 µs per update each). A sample that
arrives under a key expression the session has declared (`declare_keyexpr`) goes to the
subscribers matched once at the declaration. So the intake declares each concrete key of an
owned formation it receives on (its nodes' attitude, its gateways' RSS), up to
MAX_KEYS_PER_FORMATION, and the router, which sends a face the shortest key that face declared,
sends it the rest of them under the declared key.

An ownership change (`own`) keeps what a formation that stays owned receives whole and in order.
The new subscriptions are declared first and the old ones kept for RETIRE_S: a sample that Zenoh
was already handing to the old ones when the new ones came (its receive thread takes a sample's
subscribers, then fills their channels, waiting while one is full) still lands in an old
channel. Until the old ones are undeclared only they are drained; then what the new ones got
meanwhile follows, without what both delivered (the same bytes), until a pass finds no more.
`cofuse fuse` and the pipeline benchmark's relay (services/bench/relay.py) both receive through
this.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import zenoh
from cofuse.shared import keys
from cofuse.shared.inbox import BatchInbox
from cofuse.shared.service import Counters, ServiceRuntime

RSS, ATTITUDE = "rss", "attitude"
"""The inbox's item kinds."""
KINDS = (ATTITUDE, RSS)
"""The order a pass drains them in. Attitude first: a round is released once its nodes' samples
at or after its time are there, so the samples that came with it are taken before it."""
MAX_PAYLOAD_BYTES = 64 * 1024
"""A coordinator round of 2 nodes heard by 1 000 RNs is about 20 KiB; a larger payload is dropped
before it is copied or decoded (counted as `oversized`); the inbox itself is bounded in bytes too
(shared/inbox.py, 64 MiB)."""
INBOX_CAPACITY = 10_000
"""Messages the inbox holds at least (10 s of 10 Hz beacons from 50 two-node formations), and
more with many formations: as many as the channels can hold (see `Intake`)."""
CHANNEL_CAPACITY = 64
"""Samples per formation that the RSS or the attitude channel holds (a site-wide channel: that
many times the site's formations) until the main loop moves them into its inbox, every pass. 64
are 3 s of a formation's 20 messages a second, far longer than a pass; a full channel makes
Zenoh wait (back-pressure towards the router), and rounds the router then drops show as
`missing_rounds`."""
MAX_KEYS_PER_FORMATION = 16
"""Concrete keys declared per owned formation (module docstring): its nodes' attitude keys and
one RSS key per gateway that hears it. A publisher on more keys than that (forged names) gets no
declarations beyond them: its samples are still received, matched the slow way."""
RETIRE_S = 0.1
"""How long replaced subscriptions stay declared (and drained) after an ownership change: a
thousand times the time a sample takes between Zenoh's choice of its subscribers and its
channels, unless one is full, and the drains empty them."""
SITE_WIDE = ""
"""The name of the site-wide pair among `Intake`'s pairs (no formation is named "")."""


class Intake:
    """The channel subscriptions of `site` for the formations it is told to `own`, and the inbox
    they are drained into."""

    def __init__(self, runtime: ServiceRuntime, site: str, formations: Iterable[str],
                 counters: Counters) -> None:
        self.runtime = runtime
        self.session = runtime.session
        self.site = site
        self.every = frozenset(formations)
        self.counters = counters
        # Room in the inbox for all that the channels can hold: a pass that drains full channels
        # (the warm-up, when every track's first fix takes some 5 ms) then drops nothing that
        # the channels had kept; the byte bound still caps its memory.
        self.inbox: BatchInbox = runtime.watch(
            BatchInbox(counters, max(INBOX_CAPACITY, 2 * CHANNEL_CAPACITY * len(self.every))))
        self.owned: frozenset[str] = frozenset()
        self._pairs: dict[str, _Pair] = {}
        """The subscriptions drained every pass, by formation (SITE_WIDE: the site's)."""
        self._retiring: dict[str, _Pair] = {}
        """Subscriptions replaced by the last ownership change, until `_retire_at`."""
        self._held: dict[str, _Pair] = {}
        """The subscriptions that replaced them, drained once those are undeclared."""
        self._retire_at = 0.0
        self._seen: set[bytes] = set()
        """What the retiring subscriptions delivered: the held ones' copies are dropped."""
        self._skip: set[bytes] = set()
        """Once the retiring are undeclared, what they delivered: left out of what the channels
        hold until a pass finds no copy of it (a full channel's copies go past one drain)."""
        self._declared: dict[str, dict[str, zenoh.KeyExpr]] = {}
        """Per owned formation that had a pair of its own, the concrete keys declared (module
        docstring)."""
        self._receivers: dict[str, list[tuple[str, _Pair, object]]] = {}
        self._index()

    def own(self, formations: Iterable[str]) -> None:
        """Receive the samples of `formations` (of the site's) from now on, and no others'."""
        if self._retiring:
            self._retire()  # a change before the last one settled: settle it now
        owned = frozenset(formations) & self.every
        wanted = {SITE_WIDE} if owned == self.every else owned
        self.owned = owned
        for name in [name for name in self._pairs if name not in wanted]:
            pair = self._pairs.pop(name)
            if name == SITE_WIDE or name in owned:
                self._retiring[name] = pair
            else:
                for subscriber, _ in pair.values():
                    self.runtime.undeclare(subscriber)
        for name in wanted:
            if name not in self._pairs:
                capacity = CHANNEL_CAPACITY * (len(self.every) if name == SITE_WIDE else 1)
                formation = keys.ANY if name == SITE_WIDE else name
                pair = {kind: (self.runtime.channel_subscriber(key, capacity), capacity)
                        for kind, key in ((RSS, keys.rss(self.site, formation)),
                                          (ATTITUDE, keys.attitude(self.site, formation)))}
                (self._held if self._retiring else self._pairs)[name] = pair
        self._retire_at = time.monotonic() + RETIRE_S
        # Only a formation given up loses its declared keys: the router sends the samples of an
        # owned one under them, and a sample in flight under an undeclared key is dropped.
        for name in [name for name in self._declared if name not in owned]:
            for key_expr in self._declared.pop(name).values():
                self.session.undeclare(key_expr)
        self._index()

    def pull(self) -> None:
        """Move what the channels hold into the inbox, a batch per kind: the inbox's bookkeeping
        (and the oversized count) then costs once per pass, not per message."""
        if self._retiring:
            self._drain(self._retiring, seen=self._seen)
            if time.monotonic() >= self._retire_at:
                self._retire()
        copies = 0
        for kind in KINDS:
            payloads: list[bytes] = []
            # Most of a share's channels are empty at any pass: one try_recv each, and on.
            for name, pair, receive in self._receivers[kind]:
                sample = receive()
                if sample is not None:
                    self._receive(kind, name, pair, payloads, sample)
            if self._skip:
                drained = len(payloads)
                payloads = [payload for payload in payloads if payload not in self._skip]
                copies += drained - len(payloads)
            self.inbox.offer(kind, payloads)
        if not copies:
            self._skip = set()

    def _retire(self) -> None:
        """Undeclare the retiring subscriptions, after a last drain; the held ones are drained
        from the next pull on, without the samples both had."""
        self._drain(self._retiring, seen=self._seen)
        for pair in self._retiring.values():
            for subscriber, _ in pair.values():
                self.runtime.undeclare(subscriber)
        self._retiring = {}
        self._pairs.update(self._held)
        self._held = {}
        self._skip, self._seen = self._seen, set()
        self._index()

    def _drain(self, pairs: dict[str, _Pair], seen: set[bytes]) -> None:
        """Move what `pairs` hold into the inbox, and into `seen`."""
        for kind in KINDS:
            payloads: list[bytes] = []
            for name, pair in pairs.items():
                self._receive(kind, name, pair, payloads)
            seen.update(payloads)
            self.inbox.offer(kind, payloads)

    def _index(self) -> None:
        self._receivers = {kind: [(name, pair, pair[kind][0].try_recv)
                                  for name, pair in self._pairs.items()] for kind in KINDS}

    def _receive(self, kind: str, name: str, pair: _Pair, payloads: list[bytes],
                 sample: zenoh.Sample | None = None) -> None:
        """Append the payloads that `pair`'s channel of `kind` holds (after `sample`, taken
        from it already) to `payloads`: at most what the channel holds, so that a pass ends
        however fast samples come."""
        subscriber, capacity = pair[kind]
        receive = subscriber.try_recv
        if name == SITE_WIDE:
            owned = None if self.owned == self.every else self.owned
            declared = None
        else:
            owned = None
            declared = self._declared.setdefault(name, {})
        oversized = 0
        for _ in range(capacity):
            if sample is None:
                sample = receive()
                if sample is None:
                    break
            key, payload = sample.key_expr, sample.payload
            sample = None
            if owned is not None and keys.formation_of(str(key)) not in owned:
                continue  # a retiring site-wide pair's: another fuser's now
            if declared is not None and len(declared) < MAX_KEYS_PER_FORMATION:
                key = str(key)
                if key not in declared:
                    declared[key] = self.session.declare_keyexpr(key)
            if len(payload) > MAX_PAYLOAD_BYTES:  # dropped before it is copied
                oversized += 1
            else:
                payloads.append(payload.to_bytes())
        if oversized:
            self.counters.drop("oversized", f"a {kind} payload over {MAX_PAYLOAD_BYTES} bytes",
                               n=oversized)


_Pair = dict[str, tuple[zenoh.Subscriber, int]]
"""A formation's (or the site's) subscriptions: kind -> (subscriber, channel capacity)."""
