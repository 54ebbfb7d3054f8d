"""The sink contract: ``open`` before the loop, ``offer`` in the loop (never blocks), ``close`` after.

A :class:`QueuedSink` hands snapshots to its own worker thread through a bounded hand-off; when
the worker falls behind, the oldest snapshot is dropped and counted, so the loop's cost is one
append whatever the sink does with it.
"""

from __future__ import annotations

import logging
import threading
from abc import ABC, abstractmethod
from collections import deque
from typing import Any, Generic, TypeVar

__all__ = ["QueuedSink", "Sink"]

log = logging.getLogger(__name__)
Item = TypeVar("Item")


class Sink(ABC, Generic[Item]):
    name = "sink"

    def open(self) -> None:
        """Prepare (connect, declare, create files) before the loop starts."""

    def all_open(self) -> None:
        """Every sink of the run's drives is open (once, before the loop): work that spans them."""

    @abstractmethod
    def offer(self, item: Item) -> None:
        """Take one item from the loop; must return at once."""

    def close(self) -> None:
        """Flush what can be flushed and release everything."""

    def stats(self) -> dict[str, Any]:
        return {}


class QueuedSink(Sink[Item]):
    """A sink whose work runs in a worker thread fed by a bounded hand-off (drop-oldest, counted).

    The hand-off is a ``deque(maxlen=capacity)``: an append is one atomic operation that wakes
    nobody (waking a worker would hand it the GIL in the middle of the loop's tick); the worker
    collects what has arrived every ``poll_s``.
    """

    def __init__(self, capacity: int = 1024, batch: int = 256, poll_s: float = 0.02) -> None:
        self._items: deque[Item] = deque(maxlen=capacity)
        self._capacity = capacity
        self._batch = batch
        self._poll_s = poll_s
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self.offered = 0
        self.dropped = 0
        self.handled = 0
        self.errors = 0
        self.last_error: str | None = None

    def open(self) -> None:
        self._thread = threading.Thread(target=self._work, name=f"sink-{self.name}", daemon=True)
        self._thread.start()

    def offer(self, item: Item) -> None:
        self.offered += 1
        if len(self._items) == self._capacity:
            self.dropped += 1  # the append below pushes the oldest out
        self._items.append(item)

    @property
    def capacity(self) -> int:
        """Items the hand-off holds before the oldest is dropped."""
        return self._capacity

    @property
    def backlog(self) -> int:
        """Items waiting for the worker."""
        return len(self._items)

    def _take(self) -> list[Item]:
        items: list[Item] = []
        while len(items) < self._batch:
            try:
                items.append(self._items.popleft())
            except IndexError:
                break
        return items

    def _work(self) -> None:
        while True:
            closing = self._closing.wait(self._poll_s)
            while True:
                items = self._take()
                if not items:
                    break
                try:
                    self.handle(items)
                    self.handled += len(items)
                except Exception as error:  # a sink's failure must never reach the loop
                    self.errors += 1
                    self.last_error = f"{type(error).__name__}: {error}"
                    if self.errors <= 3:
                        log.warning("sink %s: %s", self.name, self.last_error)
            if closing:
                return

    @abstractmethod
    def handle(self, items: list[Item]) -> None:
        """Process a batch of items in the worker thread."""

    def close(self, timeout: float = 5.0) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.finish()

    def finish(self) -> None:
        """Called once after the worker has stopped (flush files, close sessions)."""

    def stats(self) -> dict[str, Any]:
        return {
            "offered": self.offered,
            "dropped": self.dropped,
            "handled": self.handled,
            "errors": self.errors,
            "last_error": self.last_error,
        }
