"""How a fuser receives: one site-wide pair of FIFO-channel subscriptions (RSS batches and
attitude), drained by the main loop into a BatchInbox as payload bytes, a batch per kind and pass.

Zenoh's receive threads put samples into the channels without running Python, so they never wait
for the GIL, which the fuser's main loop holds most of the time (as callbacks they cost the
process more CPU than the fusing). The inbox keeps bytes, not Samples, which hold Zenoh's receive
buffers (10 000 Samples are about 200 MB).

One pair whatever the fuser owns: Zenoh's receive threads (in the fuser and in the router) pay per
subscription for every sample, so a pair per owned formation cost more than receiving every
formation's samples and skipping another fuser's by key (at 150 formations, 0.5 of a core with a
pair each, 0.1 with one pair for all; two fusers sharing 300 formations took 470 µs per update
each). `cofuse fuse` and the pipeline benchmark's relay (services/bench/relay.py) both receive
through this.
"""

from __future__ import annotations

import zenoh
from cofuse.shared import keys
from cofuse.shared.inbox import BatchInbox
from cofuse.shared.service import Counters, ServiceRuntime

RSS, ATTITUDE = "rss", "attitude"
"""The inbox's item kinds."""
MAX_PAYLOAD_BYTES = 64 * 1024
"""A coordinator round of 2 nodes heard by 1 000 RNs is about 20 KiB; a larger payload is dropped
before it is copied or decoded (counted as `oversized`); the inbox itself is bounded in bytes too
(shared/inbox.py, 64 MiB)."""
INBOX_CAPACITY = 10_000
"""Messages the inbox holds at least (10 s of 10 Hz beacons from 50 two-node formations), and
more with many formations: as many as the channels can hold (see `Intake`)."""
CHANNEL_CAPACITY = 64
"""Samples per formation of the site that the RSS or the attitude subscription's channel holds
until the main loop moves them into its inbox, every pass. 64 are 3 s of a formation's 20
messages a second, far longer than a pass; a full channel makes Zenoh wait (back-pressure towards
the router), and rounds the router then drops show as `missing_rounds`."""


class Intake:
    """The pair of channel subscriptions of `site` and the inbox they are drained into.

    `only`: the formations whose samples are kept (None: every formation's), which a fuser sharing
    the site with others sets to those it owns."""

    def __init__(self, runtime: ServiceRuntime, site: str, formations: int,
                 counters: Counters) -> None:
        self.counters = counters
        capacity = CHANNEL_CAPACITY * formations
        self.channels = {kind: (runtime.channel_subscriber(key, capacity), capacity)
                         for kind, key in ((RSS, keys.rss(site)),
                                           (ATTITUDE, keys.attitude(site)))}
        # Room in the inbox for all that the channels can hold: a pass that drains full channels
        # (the warm-up, when every track's first fix takes some 5 ms) then drops nothing that
        # the channels had kept; the byte bound still caps its memory.
        self.inbox: BatchInbox = runtime.watch(
            BatchInbox(counters, max(INBOX_CAPACITY, 2 * capacity)))
        self.only: frozenset[str] | None = None

    def pull(self) -> None:
        """Move what the channels hold into the inbox. Attitude first: a round is released once
        its nodes' samples at or after its time are there, so the samples that came with it are
        taken before it."""
        for kind in (ATTITUDE, RSS):
            self._drain(kind, *self.channels[kind])

    def _drain(self, kind: str, subscriber: zenoh.Subscriber, capacity: int) -> None:
        """Queue what the channel holds as one batch of `kind`: the inbox's bookkeeping (and the
        oversized count) then costs once per pass, not per message."""
        payloads: list[bytes] = []
        oversized = 0
        only = self.only
        receive = subscriber.try_recv
        # At most what the channel holds, so that a pass ends however fast samples come.
        for _ in range(capacity):
            sample = receive()
            if sample is None:
                break
            if only is not None and keys.formation_of(str(sample.key_expr)) not in only:
                continue  # another fuser's: it receives the same sample
            payload = sample.payload
            if len(payload) > MAX_PAYLOAD_BYTES:  # dropped before it is copied
                oversized += 1
            else:
                payloads.append(payload.to_bytes())
        if oversized:
            self.counters.drop("oversized", f"a {kind} payload over {MAX_PAYLOAD_BYTES} bytes",
                               n=oversized)
        self.inbox.offer(kind, payloads)
