"""Recordings of a run: the raw CAN traffic (python-can's own log writers) and the per-tick estimates.

Both are :class:`QueuedSink` workers: the loop (or the driver's frame tap) only appends to a
bounded hand-off; a full hand-off drops the oldest entry and counts it in ``run.json``.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import can

from pieso_hil.sinks.base import QueuedSink

__all__ = ["TRAJECTORY_COLUMNS", "CanRecorder", "TrajectoryRecorder"]


class CanRecorder(QueuedSink[can.Message]):
    """Every frame the drive received or sent, in that order, via ``can.Logger`` (format by suffix:
    ``.log`` candump, ``.asc``, ``.blf``, ``.csv``)."""

    name = "can_log"

    def __init__(self, path: Path, capacity: int = 200_000, channel: Any = None) -> None:
        super().__init__(capacity=capacity, batch=4096)
        self.path = path
        #: the bus's channel, for a frame that names none (the host's own, on a shared bus)
        self.channel = channel
        self._writer: Any = None

    def open(self) -> None:
        self._writer = can.Logger(str(self.path))  # raises at start, where a bad path is known
        super().open()

    def tap(self, message: can.Message) -> None:
        """The driver's frame tap: one append, never blocks."""
        if message.channel is None:  # else the log's writer names its own default (vcan0)
            message.channel = self.channel
        self.offer(message)

    def handle(self, items: list[can.Message]) -> None:
        for message in items:
            self._writer.on_message_received(message)

    def finish(self) -> None:
        if self._writer is not None:
            self._writer.stop()
            self._writer = None

    def stats(self) -> dict[str, Any]:
        return super().stats() | {"path": self.path.name}


TRAJECTORY_COLUMNS = ("tick", "t", "position", "velocity", "command", "total_disturbance")


class TrajectoryRecorder(QueuedSink[Any]):
    """``trajectory.csv``: one row per tick (the newest sample's time and the estimates after it),
    with every float at full precision (``repr``), so a replay can be compared to 1e-9."""

    name = "trajectory"

    def __init__(
        self, path: Path, parameter_names: list[str], order: int, capacity: int = 100_000
    ) -> None:
        super().__init__(capacity=capacity, batch=4096)
        self.path = path
        self.header = [
            *TRAJECTORY_COLUMNS,
            *(f"x{i}_hat" for i in range(1, order + 1)),
            *(f"theta_{name}" for name in parameter_names),
        ]
        self._stream: Any = None
        self._writer: Any = None

    def open(self) -> None:
        self._stream = self.path.open("w", newline="", encoding="utf-8")
        self._writer = csv.writer(self._stream)
        self._writer.writerow(self.header)
        super().open()

    def handle(self, items: list[Any]) -> None:
        rows = []
        for record in items:
            s = record.snapshot
            rows.append(
                [
                    record.tick,
                    repr(s.t),
                    repr(s.position),
                    repr(s.velocity),
                    repr(s.command),
                    repr(s.total_disturbance),
                    *map(repr, s.x_hat),
                    *map(repr, s.theta_hat),
                ]
            )
        self._writer.writerows(rows)

    def finish(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
