"""The fuser's receive path (services/fuse/intake.py) against a real router: a fuser sharing the site
subscribes to and receives only its own formations, every concrete key it receives on is
declared (up to the cap), and ownership changes while samples flow neither lose nor repeat a
sample of a formation that stays owned."""

from __future__ import annotations

import threading

import pytest
import zenoh
from cofuse.services.fuse.intake import ATTITUDE, MAX_KEYS_PER_FORMATION, RSS, Intake
from cofuse.shared import keys
from cofuse.shared.service import Counters, ServiceRuntime, ZenohSettings

from tests.integration.conftest import Publisher, client_config, poll

SITE = "lab"
FORMATIONS = ("a", "b", "c")
PROBE = b"probe"


@pytest.fixture
def runtime(router):
    settings = ZenohSettings(connect=(router.endpoint,))
    with ServiceRuntime(settings, SITE, "fuse", "test", Counters()) as service:
        yield service


@pytest.fixture
def publisher(router):
    with zenoh.open(client_config(router.endpoint)) as session:
        yield Publisher(session)


class Taken:
    """What an intake has delivered to its inbox, in order: (kind, payload) without the probes."""

    def __init__(self, intake: Intake) -> None:
        self.intake = intake
        self.items: list[tuple[str, bytes]] = []
        self.probes = 0

    def drain(self) -> Taken:
        self.intake.pull()
        for kind, payload in self.intake.inbox.take(len(self.intake.inbox)):
            if payload == PROBE:
                self.probes += 1
            else:
                self.items.append((kind, payload))
        return self

    def routed(self, publisher: Publisher, keys_: list[str]) -> None:
        """Wait until the router sends the intake what is put on each of `keys_` (its
        subscriptions reach the router some time after they are declared)."""
        for key in keys_:
            before = self.probes

            def arrived() -> bool:
                publisher.put(key, PROBE)
                return self.drain().probes > before
            assert poll(arrived, 30, interval=0.05), f"nothing put on {key} reached the intake"

    def numbers(self, name: str) -> list[int]:
        return [int(p.split()[1]) for _, p in self.items if p.split()[0] == name.encode()]


def test_a_share_subscribes_to_and_receives_its_formations_only(runtime, publisher):
    intake = Intake(runtime, SITE, FORMATIONS, Counters())
    intake.own({"a", "b"})
    subscribed = sorted(str(pair[kind][0].key_expr) for pair in intake._pairs.values()
                        for kind in (RSS, ATTITUDE))
    assert subscribed == sorted([keys.rss(SITE, n) for n in "ab"]
                                + [keys.attitude(SITE, n) for n in "ab"])
    taken = Taken(intake)
    taken.routed(publisher, [keys.rss(SITE, n, "gw1") for n in "ab"]
                 + [keys.attitude(SITE, n, "mn1") for n in "ab"])
    sent = []
    for name in FORMATIONS:
        for n in range(5):
            publisher.put(keys.rss(SITE, name, "gw1"), f"{name} {n} rss".encode())
            publisher.put(keys.attitude(SITE, name, "mn1"), f"{name} {n} attitude".encode())
            if name != "c":
                sent += [(RSS, f"{name} {n} rss".encode()),
                         (ATTITUDE, f"{name} {n} attitude".encode())]
    assert poll(lambda: len(taken.drain().items) >= len(sent), 30), taken.items
    assert sorted(taken.items) == sorted(sent)


def test_each_received_key_is_declared_up_to_the_cap(runtime, publisher):
    intake = Intake(runtime, SITE, FORMATIONS, Counters())
    intake.own({"a"})
    taken = Taken(intake)
    taken.routed(publisher, [keys.rss(SITE, "a", "gw0")])
    gateways = [f"gw{n}" for n in range(MAX_KEYS_PER_FORMATION + 4)]
    for gateway in gateways:
        publisher.put(keys.rss(SITE, "a", gateway), f"{gateway} 0".encode())
    assert poll(lambda: len(taken.drain().items) >= len(gateways), 30), taken.items
    assert sorted(p for _, p in taken.items) == sorted(f"{g} 0".encode() for g in gateways)
    declared = intake._declared["a"]
    assert len(declared) == MAX_KEYS_PER_FORMATION
    assert set(declared) <= {keys.rss(SITE, "a", g) for g in gateways}
    # A formation given up takes its subscriptions and declarations with it.
    intake.own({"b"})
    assert set(intake._pairs) == {"b"} and "a" not in intake._declared


def test_ownership_changes_lose_and_repeat_nothing_of_what_stays_owned(runtime, router,
                                                                       publisher):
    """Numbered samples stream on a's and b's keys while the intake goes from the whole site
    (the site-wide pair) to {a} (a pair of a's), back to the whole site, then to {b}. a, owned
    until the last change, has each of its numbers once and in order; so has b from the moment
    it is owned again to the end of the stream."""
    intake = Intake(runtime, SITE, FORMATIONS, Counters())
    intake.own(FORMATIONS)
    taken = Taken(intake)
    taken.routed(publisher, [keys.attitude(SITE, n, "mn1") for n in "ab"])
    count = 3000
    stop = threading.Event()

    def stream() -> None:
        with zenoh.open(client_config(router.endpoint)) as session:
            out = Publisher(session)
            for n in range(count):
                for name in "ab":
                    if stop.is_set():
                        return
                    out.put(keys.attitude(SITE, name, "mn1"), f"{name} {n}".encode())

    streaming = threading.Thread(target=stream)
    streaming.start()
    try:
        for after, owned in ((300, {"a"}), (1200, set(FORMATIONS)), (2100, {"b"})):
            assert poll(lambda: len(taken.drain().numbers("a")) >= after, 60), \
                (after, len(taken.items))
            if owned == set(FORMATIONS):
                regained_at = len(taken.items)
            intake.own(owned)
        assert poll(lambda: count - 1 in taken.drain().numbers("b"), 60), len(taken.items)
    finally:
        stop.set()
        streaming.join(timeout=60)
    a = taken.numbers("a")
    assert a == list(range(len(a))) and len(a) >= 2100, "a's samples lost or repeated"
    b_again = [int(p.split()[1]) for _, p in taken.items[regained_at:] if p.startswith(b"b ")]
    assert b_again == list(range(b_again[0], count)), "b's samples lost or repeated"
