"""The live viewers' recording stream, fed from a thread of its own.

rerun-sdk's channels are bounded: a viewer that stalls (SIGSTOP, a saturated browser) fills
them, and then ``send_columns``, ``flush`` and ``disconnect`` block, ``flush(timeout_sec=...)``
included (measured with rerun-sdk 0.41). So no thread the run waits for ever calls the live
stream: :class:`LiveFeed` owns it, takes finished batches through a bounded hand-off
(drop-oldest, counted) and, at stop, gets ``stop_timeout_s`` to deliver the rest. A feed that
is still blocked then is abandoned (its thread is a daemon) and counted, never an error of the run.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

__all__ = ["LiveBatch", "LiveFeed"]


@dataclass(frozen=True)
class LiveBatch:
    """One period's columns: ``(entity path, indexes, column)`` per entity, and its ticks."""

    sends: list[tuple[str, list[Any], Any]]
    rows: int


class LiveFeed:
    """Sends :class:`LiveBatch` es to ``stream`` from a daemon thread; never blocks the caller."""

    def __init__(self, stream: Any, capacity: int) -> None:
        self.stream = stream
        self._batches: deque[LiveBatch] = deque()
        self._capacity = capacity
        self._wake = threading.Condition()
        self._closing = False
        self._in_flight = 0  # rows of the batch being sent
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._work, name="sink-rerun-live", daemon=True)
        self.batches_sent = 0
        self.rows_sent = 0  # handed to rerun-sdk
        self.rows_dropped = 0  # never handed over: the hand-off was full, or the stop came first
        self.flushed: bool | None = None  # the final flush confirmed (None: it never returned)
        self.abandoned = False
        self.last_error: str | None = None
        self._flush_timeout_s = 0.0
        self._final: dict[str, Any] | None = None  # the figures when the feed was abandoned

    def start(self) -> None:
        self._thread.start()

    def put(self, batch: LiveBatch) -> None:
        """Queue ``batch``; with ``capacity`` batches waiting, the oldest is dropped and counted."""
        with self._wake:
            if self._closing:
                self.rows_dropped += batch.rows
                return
            if len(self._batches) >= self._capacity:
                self.rows_dropped += self._batches.popleft().rows
            self._batches.append(batch)
            self._wake.notify()

    def _work(self) -> None:
        try:
            while True:
                with self._wake:
                    while not self._batches and not self._closing:
                        self._wake.wait()
                    if not self._batches:
                        break
                    batch = self._batches.popleft()
                    self._in_flight = batch.rows
                for path, indexes, column in batch.sends:
                    self.stream.send_columns(path, indexes, column)
                    time.sleep(0)  # hand the GIL to the loop between calls
                with self._wake:
                    self._in_flight = 0
                    if not self.abandoned:  # else already counted as dropped
                        self.batches_sent += 1
                        self.rows_sent += batch.rows
            try:
                self.stream.flush(timeout_sec=self._flush_timeout_s)
                self.flushed = True
            except Exception as error:  # a viewer that is gone: what it missed is counted
                self.flushed = False
                self.last_error = f"flush: {type(error).__name__}: {error}"
            self.stream.disconnect()
        except Exception as error:  # a send that failed: the rest is not delivered
            self.last_error = f"{type(error).__name__}: {error}"
        finally:
            self._done.set()

    def close(self, timeout_s: float) -> bool:
        """Deliver what is queued and flush within ``timeout_s``; False: the feed was abandoned."""
        deadline = time.monotonic() + timeout_s
        self._flush_timeout_s = max(0.0, timeout_s / 2)
        with self._wake:
            self._closing = True
            self._wake.notify()
        if not self._thread.is_alive() and not self._done.is_set():
            return True  # never started
        finished = self._done.wait(max(0.0, deadline - time.monotonic()))
        if not finished:
            with self._wake:
                self.abandoned = True
                self.rows_dropped += sum(b.rows for b in self._batches) + self._in_flight
                self._batches.clear()
                # what the thread does after the deadline reached no one in time: not counted
                self._final = self._figures()
        return finished

    def stats(self) -> dict[str, Any]:
        """Batches and rows handed to rerun-sdk, rows never handed over, whether the final flush
        was confirmed (None: not within ``stop_timeout_s``), whether the feed was abandoned."""
        return self._final if self._final is not None else self._figures()

    def _figures(self) -> dict[str, Any]:
        return {
            "batches_sent": self.batches_sent,
            "rows_sent": self.rows_sent,
            "rows_dropped": self.rows_dropped,
            "flushed": self.flushed,
            "abandoned": self.abandoned,
            "last_error": self.last_error,
        }
