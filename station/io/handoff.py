"""Batches from the tick to one sender thread: bounded, the oldest dropped, never blocking.

Used by the sinks that send a tick's records somewhere slow (the Foxglove live view, the
monitor echo): the tick only ``put``s; the sender ``take``s, works, and calls ``done``.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DropOldest(Generic[T]):
    """A bounded handoff queue: when full, ``put`` drops the oldest item (``dropped`` counts)."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"DropOldest: maxlen must be >= 1, got {maxlen}")
        self.maxlen = maxlen
        self.dropped = 0
        self._items: deque[T] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._busy = False  # the consumer works on an item it took

    def put(self, item: T) -> None:
        """Queue ``item`` (ignored once closed). Never blocks."""
        with self._cond:
            if self._closed:
                return
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify_all()

    def take(self) -> T | None:
        """The next item, waiting for one; None once closed and empty (the consumer stops)."""
        with self._cond:
            self._busy = False
            self._cond.notify_all()
            self._cond.wait_for(lambda: self._items or self._closed)
            if not self._items:
                return None
            self._busy = True
            return self._items.popleft()

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until every queued item was taken and worked on; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._items and not self._busy, timeout_s)

    def close(self) -> bool:
        """No more puts; the consumer drains what is queued, then gets None. False if closed."""
        with self._cond:
            if self._closed:
                return False
            self._closed = True
            self._cond.notify_all()
            return True
