"""Which fuser instance fuses which formation: rendezvous hashing over the live instances.

Every `cofuse fuse` of a site declares a liveliness token `cofuse/{site}/shard/fuse/{instance}`
once it is ready to fuse (it has a model and its numerical stack). Each instance sees the same
set of tokens and computes, for every formation it may run, the owner: the live instance with the
highest hash of (formation, instance) — rendezvous (highest-random-weight) hashing, Thaler &
Ravishankar 1998. Every instance agrees without talking to the others, and when one joins or
leaves only the formations it gains or had move (about 1/F of them), not a reshuffle of all.

The hash is BLAKE2b of the two names, so it is the same in every process and on every machine
(Python's built-in `hash` is salted per process).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def weight(formation: str, instance: str) -> int:
    digest = hashlib.blake2b(f"{formation}\x00{instance}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(formation: str, instances: Iterable[str]) -> str | None:
    """The instance that fuses `formation` (ties, which need a 64-bit collision, go to the
    greater name); None without instances."""
    return max(instances, key=lambda i: (weight(formation, i), i), default=None)


class ShardMap:
    """The formations `me` owns among `candidates`, as instances come and go."""

    def __init__(self, me: str, candidates: Iterable[str]) -> None:
        self.me = me
        self.candidates = tuple(candidates)
        self.instances: set[str] = {me}
        self.owned: set[str] = set(self._owned())

    def _owned(self) -> list[str]:
        return [f for f in self.candidates if owner(f, self.instances) == self.me]

    def update(self, instances: Iterable[str]) -> tuple[list[str], list[str]]:
        """Take the live instances (`me` always counts); (gained, lost) formations."""
        self.instances = set(instances) | {self.me}
        now = set(self._owned())
        gained = [f for f in self.candidates if f in now and f not in self.owned]
        lost = [f for f in self.candidates if f in self.owned and f not in now]
        self.owned = now
        return gained, lost
