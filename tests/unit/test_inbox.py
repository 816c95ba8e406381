"""The service inbox: both limits drop (counted) instead of blocking, FIFO order, depth, bytes and
queue age, and the Health gauges built from them."""

from __future__ import annotations

import queue
import threading

import pytest

from cofuse.shared.inbox import BatchInbox, Inbox
from cofuse.shared.messages import Health, MessageError, decode, encode
from cofuse.shared.service import Counters


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        self.copied = True
        return self.data

    def __len__(self) -> int:
        return len(self.data)


class Sample:
    """What offer_payload reads of a zenoh.Sample."""

    def __init__(self, data: bytes) -> None:
        self.payload = Payload(data)


def test_count_limit_drops_the_newest_and_counts_it():
    counters = Counters()
    inbox = Inbox(counters, capacity=2)
    assert inbox.offer("a") and inbox.offer("b")
    assert not inbox.offer("c")
    assert counters["inbox_full"] == 1
    assert [inbox.get_nowait(), inbox.get_nowait()] == ["a", "b"]
    with pytest.raises(queue.Empty):
        inbox.get_nowait()


def test_byte_limit_counts_payload_bytes_and_frees_them_when_taken():
    counters = Counters()
    inbox = Inbox(counters, capacity=100, max_bytes=10, reason="status_inbox_full")
    assert inbox.offer_payload("rss", Sample(b"123456"))
    assert inbox.bytes == 6
    assert not inbox.offer_payload("rss", Sample(b"12345"))  # 11 bytes would not fit
    assert counters["status_inbox_full"] == 1
    assert inbox.get_nowait() == ("rss", b"123456")  # the bytes, not the sample
    assert inbox.bytes == 0
    assert inbox.offer_payload("rss", Sample(b"12345"))
    assert inbox.bytes == 5


def test_an_item_larger_than_the_whole_budget_is_oversized_even_when_empty():
    counters = Counters()
    inbox = Inbox(counters, capacity=100, max_bytes=10)
    assert not inbox.offer("huge", 11)
    assert counters["oversized_input"] == 1 and counters["inbox_full"] == 0
    assert len(inbox) == 0


def test_a_payload_over_the_payload_limit_is_oversized_and_never_copied():
    counters = Counters()
    inbox = Inbox(counters, capacity=100, max_payload_bytes=4)
    huge = Sample(b"12345")
    assert not inbox.offer_payload("rss", huge)
    assert counters["oversized"] == 1 and not hasattr(huge.payload, "copied")
    assert inbox.offer_payload("rss", Sample(b"1234")) and len(inbox) == 1


def test_oldest_age_and_max_wait_follow_the_enqueue_times():
    clock = FakeClock()
    inbox = Inbox(Counters(), capacity=10, clock=clock)
    assert inbox.oldest_age() == 0.0
    inbox.offer("a")
    clock.now += 0.5
    inbox.offer("b")
    clock.now += 0.25
    assert inbox.oldest_age() == pytest.approx(0.75)
    assert inbox.get_nowait() == "a"  # waited 0.75 s
    assert inbox.oldest_age() == pytest.approx(0.25)
    gauges = inbox.gauges()
    assert gauges == {"inbox_depth": 1.0, "inbox_bytes": 0.0,
                      "inbox_oldest_age_s": pytest.approx(0.25),
                      "inbox_max_wait_s": pytest.approx(0.75),
                      "inbox_capacity": 10.0, "inbox_max_bytes": float(inbox.max_bytes)}
    # A new period: only what waited since counts (here the item still queued, now 1.25 s old).
    clock.now += 1.0
    assert inbox.gauges()["inbox_max_wait_s"] == pytest.approx(1.25)
    inbox.get_nowait()
    assert inbox.gauges()["inbox_max_wait_s"] == pytest.approx(1.25)
    assert inbox.gauges()["inbox_max_wait_s"] == 0.0


def test_take_returns_a_burst_in_order_up_to_the_limit():
    inbox = Inbox(Counters(), capacity=10, name="queries")
    for item in range(5):
        inbox.offer(item)
    assert inbox.take(3) == [0, 1, 2]
    assert inbox.take(10) == [3, 4]
    assert inbox.take(10, timeout=0.01) == []
    assert set(inbox.gauges()) == {"queries_depth", "queries_bytes", "queries_oldest_age_s",
                                   "queries_max_wait_s", "queries_capacity",
                                   "queries_max_bytes"}


def test_get_waits_for_an_item_from_another_thread():
    inbox = Inbox(Counters(), capacity=10)
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)
    threading.Timer(0.05, inbox.offer, ("late",)).start()
    assert inbox.get(timeout=5.0) == "late"


def test_offers_from_many_threads_never_exceed_either_limit():
    counters = Counters()
    inbox = Inbox(counters, capacity=500, max_bytes=3000)

    def flood() -> None:
        for _ in range(1000):
            inbox.offer("x", 4)

    threads = [threading.Thread(target=flood) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(inbox) == 500 and inbox.bytes == 2000
    assert counters["inbox_full"] == 4000 - 500


def test_health_carries_gauges_and_rejects_non_finite_ones():
    health = Health(t_ns=1, service="viz", instance="main", started_ns=1,
                    counters={"inbox_full": 2}, gauges={"inbox_oldest_age_s": 0.125})
    assert decode(Health, encode(health)).gauges == {"inbox_oldest_age_s": 0.125}
    bad = encode(Health(t_ns=1, service="viz", instance="main", started_ns=1)).replace(
        b"\xa6gauges\x80", b"\xa6gauges\x81\xa1x\xcb\x7f\xf8\x00\x00\x00\x00\x00\x00")
    with pytest.raises(MessageError, match="gauges"):
        decode(Health, bad)


def test_a_batch_inbox_keeps_the_order_and_splits_batches_at_the_limit():
    inbox = BatchInbox(Counters(), capacity=10)
    assert inbox.offer("attitude", [b"a1", b"a2"]) == 2
    assert inbox.offer("rss", [b"r1", b"r2", b"r3"]) == 3
    assert inbox.offer("rss", []) == 0
    assert (len(inbox), inbox.bytes) == (5, 10)
    assert inbox.take(3) == [("attitude", b"a1"), ("attitude", b"a2"), ("rss", b"r1")]
    assert (len(inbox), inbox.bytes) == (2, 4)
    assert inbox.take(10) == [("rss", b"r2"), ("rss", b"r3")]
    assert inbox.take(10) == [] and (len(inbox), inbox.bytes) == (0, 0)


def test_a_batch_inbox_drops_what_does_not_fit_as_an_inbox_does():
    counters = Counters()
    inbox = BatchInbox(counters, capacity=3, max_bytes=10)
    assert inbox.offer("rss", [b"1234", b"12345678901", b"12", b"123", b"1234"]) == 3
    assert counters["oversized_input"] == 1  # larger than the whole budget
    assert counters["inbox_full"] == 1  # the last: 3 items queued already
    assert inbox.take(5) == [("rss", b"1234"), ("rss", b"12"), ("rss", b"123")]
    assert inbox.offer("rss", [b"1234567", b"1234"]) == 1  # 11 bytes would not fit
    assert counters["inbox_full"] == 2 and inbox.bytes == 7


def test_a_batch_inbox_measures_waits_from_when_each_batch_was_queued():
    clock = FakeClock()
    inbox = BatchInbox(Counters(), capacity=10, clock=clock)
    assert inbox.gauges()["inbox_oldest_age_s"] == 0.0
    inbox.offer("rss", [b"a", b"b"])
    clock.now += 0.5
    inbox.offer("rss", [b"c"])
    clock.now += 0.25
    assert inbox.take(1) == [("rss", b"a")]  # its batch waited 0.75 s; b is still queued
    assert inbox.gauges() == {"inbox_depth": 2.0, "inbox_bytes": 2.0,
                              "inbox_oldest_age_s": pytest.approx(0.75),
                              "inbox_max_wait_s": pytest.approx(0.75),
                              "inbox_capacity": 10.0, "inbox_max_bytes": float(inbox.max_bytes)}
    clock.now += 1.0
    assert inbox.take(5) == [("rss", b"b"), ("rss", b"c")]
    assert inbox.gauges()["inbox_max_wait_s"] == pytest.approx(1.75)
    assert inbox.gauges()["inbox_max_wait_s"] == 0.0


def test_a_full_batch_inbox_counts_every_payload_it_drops_in_one_call():
    # An overloaded fuser offers thousands of payloads a pass to a full inbox: each is counted,
    # under the counters' lock once per offer rather than once per payload.
    calls = []

    class Recording(Counters):
        def drop(self, reason, detail="", n=1):
            calls.append((reason, n))
            super().drop(reason, detail, n)

    counters = Recording()
    inbox = BatchInbox(counters, capacity=3)
    assert inbox.offer("rss", [b"x"] * 1000) == 3
    assert counters["inbox_full"] == 997
    assert calls == [("inbox_full", 997)]
    assert inbox.offer("rss", [b"y"] * 5) == 0
    assert counters["inbox_full"] == 1002 and calls[-1] == ("inbox_full", 5)
