"""The queued sample publisher: a burst the bus cannot take at once arrives whole, in order."""

from __future__ import annotations

import struct
import threading
import time

import pytest

pytest.importorskip("zenoh")

from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.nodes.queued import QueuedPublisher  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

KEY = "lfh/q1/sample"


class Counter:
    def __init__(self) -> None:
        self.events: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, name: str) -> None:
        with self._lock:
            self.events.append(name)


@pytest.mark.timeout(60)
def test_a_burst_of_samples_arrives_whole_and_in_order() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got: list[int] = []
    n = 4000

    def slow_reader(s) -> None:  # 0.5 ms per sample: the link backs up to the sender
        got.append(struct.unpack("<Q", bytes(s.payload.to_bytes())[:8])[0])
        time.sleep(0.0005)

    with open_session(BusSettings(listen=[endpoint])) as rx, \
            open_session(BusSettings(listen=[], connect=[endpoint])) as tx:
        sub = rx.declare_subscriber(KEY, slow_reader)
        time.sleep(0.5)  # the two peers connect
        events = Counter()
        pub = QueuedPublisher(tx, KEY, events, "sample", max_queued=n)
        for i in range(n):  # 64 kB each, as fast as Python goes
            assert pub.put(lambda i=i: struct.pack("<Q", i) + bytes(65536))
        pub.close(timeout_s=30.0)
        assert wait_until(lambda: len(got) == n, 20.0), len(got)
        sub.undeclare()
    assert got == list(range(n))
    assert events.events == []


def test_a_full_queue_drops_and_counts_instead_of_growing() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    release = threading.Event()
    with open_session(BusSettings(listen=[endpoint])) as tx:
        events = Counter()
        pub = QueuedPublisher(tx, KEY, events, "sample", max_queued=5)

        def stuck() -> bytes:  # the sender thread waits here: the queue fills behind it
            release.wait(10.0)
            return b"x"

        assert pub.put(stuck)
        assert wait_until(lambda: pub._queue.qsize() == 0, 5.0)
        accepted = [pub.put(lambda: b"y") for _ in range(8)]
        release.set()
        pub.close()
    assert accepted == [True] * 5 + [False] * 3
    assert events.events == ["dropped/sample/queue_full"] * 3


def test_a_failing_build_is_counted_and_the_sender_keeps_going() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got: list[bytes] = []
    with open_session(BusSettings(listen=[endpoint])) as tx:
        sub = tx.declare_subscriber(KEY, lambda s: got.append(bytes(s.payload.to_bytes())))
        events = Counter()
        pub = QueuedPublisher(tx, KEY, events, "sample")
        pub.put(lambda: 1 / 0)
        pub.put(lambda: b"after")
        pub.close()
        assert wait_until(lambda: got == [b"after"], 5.0), got
        sub.undeclare()
    assert events.events == ["fault/publish_sample"]
