"""Produce an iterator's items in a background thread, a bounded number ahead of the consumer.

Decoding a video frame (OpenCV releases the GIL while it decodes) then overlaps with tracking the
previous one, which on 2 cores hides most of the decode time of `sonojoint evaluate`.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")

_POLL_S = 0.1  # how often a blocked producer checks whether the consumer has gone


@dataclass(frozen=True)
class _End:
    error: BaseException | None  # what the producer raised, re-raised in the consumer


def read_ahead(items: Iterator[T], depth: int = 8) -> Generator[T, None, None]:
    """Yield `items` in order, produced up to `depth` ahead by a daemon thread.

    An exception in the producer is raised here, at the point the consumer reaches it. If the
    consumer stops early (closes this generator), the producer stops too and `items` is closed
    in its own thread, so a decoder's `finally` (releasing the file) still runs.
    """
    buffer: queue.Queue[T | _End] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: T | _End) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(_End(None))
        except BaseException as err:  # handed to the consumer, which raises it
            put(_End(err))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=produce, name="read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item = buffer.get()
            if isinstance(item, _End):
                if item.error is not None:
                    raise item.error
                return
            yield item
    finally:
        stop.set()
        thread.join()
