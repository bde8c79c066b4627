"""forensic/prefetch.py: an iterator run ahead on a thread."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from forensic.prefetch import prefetched


def test_the_items_in_order() -> None:
    assert list(prefetched(range(1000), ahead=3)) == list(range(1000))
    assert list(prefetched([])) == []


def test_an_error_is_raised_at_its_item() -> None:
    def items() -> Iterator[int]:
        yield 1
        yield 2
        raise ValueError("row group 3: damaged")

    got = []
    with pytest.raises(ValueError, match="row group 3"):
        for x in prefetched(items()):
            got.append(x)
    assert got == [1, 2]


def test_the_producer_runs_ahead_on_another_thread() -> None:
    threads: list[str] = []

    def items() -> Iterator[int]:
        for i in range(3):
            threads.append(threading.current_thread().name)
            yield i

    it = prefetched(items(), ahead=2)
    assert next(it) == 0
    time.sleep(0.2)
    assert len(threads) == 3  # the next two produced while the caller held the first
    assert set(threads) == {"forensic-prefetch"}
    assert list(it) == [1, 2]


def test_stopping_early_stops_the_producer() -> None:
    made: list[int] = []

    def items() -> Iterator[int]:
        for i in range(10_000):
            made.append(i)
            yield i

    for x in prefetched(items(), ahead=1):
        if x == 5:
            break
    time.sleep(0.1)
    assert len(made) <= 8
    assert not any(t.name == "forensic-prefetch" for t in threading.enumerate())
