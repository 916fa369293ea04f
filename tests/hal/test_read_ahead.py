"""read_ahead: same items in the same order, the producer's error raised, early stops clean."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from hal.read_ahead import read_ahead


def test_items_arrive_in_order_whatever_the_depth() -> None:
    for depth in (1, 3, 100):
        assert list(read_ahead(iter(range(50)), depth)) == list(range(50))


def test_the_producers_error_is_raised_after_the_items_before_it() -> None:
    def failing() -> Iterator[int]:
        yield 1
        yield 2
        raise ValueError("the video ended early")

    received = []
    with pytest.raises(ValueError, match="ended early"):
        for item in read_ahead(failing()):
            received.append(item)
    assert received == [1, 2]


def test_stopping_early_closes_the_source_in_its_thread() -> None:
    closed = threading.Event()

    def endless() -> Iterator[int]:
        try:
            n = 0
            while True:
                yield n
                n += 1
        finally:
            closed.set()  # where a decoder releases its file

    items = read_ahead(endless(), depth=2)
    assert [next(items) for _ in range(5)] == [0, 1, 2, 3, 4]
    items.close()
    assert closed.wait(5.0)
