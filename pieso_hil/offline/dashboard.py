"""The Rerun dashboard of a replay: the live run's sink and layout, one tick per processed sample.

A replay runs as fast as it can; each processed sample is offered to
:class:`~pieso_hil.sinks.rerun.sink.RerunSink` as the live loop offers a tick (tick = the
sample's index, time = the sample's drive time since the first's, s: a lost stretch of the log is
as long on the time axis as it was on the drive), so the dashboard, its chunking and its run.rrd
are the live run's. Offline nothing must be dropped: the replay waits for the sink's
worker when its hand-off is nearly full (the live loop never waits; it counts drops).

A sample is offered once the command that answers it is known, at the next sample (or the end):
the live loop's tick shows the command it decided from its sample, which in the log is the
command frame after the sample (where there is none, the drive held the one before, shown).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pieso_hil.config import RunConfig
from pieso_hil.core.pipeline import Snapshot, TickRecord
from pieso_hil.runtime.clock import LoopStats
from pieso_hil.sinks.rerun.config import RerunSinkConfig

__all__ = ["ReplayDashboard"]


class ReplayDashboard:
    """What :class:`RerunSink` reads of a run, for a replay; ``sample`` after each sample."""

    def __init__(self, rerun: RerunSinkConfig, config: RunConfig, run_dir: Path) -> None:
        self.rerun = rerun
        self.config = config
        self.run_dir = run_dir
        self.true_parameters: tuple[float, ...] | None = None
        self.recording_id: str | None = None
        self.clock = SimpleNamespace(stats=LoopStats(period_s=1.0 / config.loop.rate_hz))
        self.pipeline: Any = None
        self.sink: Any = None
        self._pending: tuple[Snapshot, float] | None = None  # a sample and its compute, s
        self._first_t: float | None = None  # s, the drive time of the first sample offered

    def sample(self, pipeline: Any, compute_s: float) -> None:
        """Offer the pipeline's state after one sample (``compute_s``: what it took, s)."""
        if self.sink is None:  # the replay builds the pipeline: open at its first sample
            from pieso_hil.sinks.rerun.sink import RerunSink

            self.pipeline = pipeline
            sink = RerunSink(self.rerun, self)
            sink.open()
            self.sink = sink
        self._offer_pending()
        self._pending = (pipeline.identification.snapshot(pipeline.command), compute_s)

    def _offer_pending(self) -> None:
        """The sample before, with the command sent since it (the pipeline's now)."""
        if self._pending is None:
            return
        snapshot, compute_s = self._pending
        self._pending = None
        snapshot = dataclasses.replace(snapshot, command=self.pipeline.command)
        stats = self.clock.stats
        if self._first_t is None:
            self._first_t = snapshot.t
        while self.sink.backlog >= self.sink.capacity - 1:
            time.sleep(0.002)  # offline: wait for the worker rather than drop
        self.sink.offer(TickRecord(stats.ticks, snapshot.t - self._first_t, 0.0, snapshot))
        stats.record(0.0, compute_s)  # as the loop's clock: the tick's row, then its count
        stats.ticks += 1
        stats.ticks_run += 1

    def close(self) -> dict[str, Any] | None:
        """Flush and close the sink; its figures for run.json (None if no sample came)."""
        if self.sink is None:
            return None
        self._offer_pending()
        self.sink.close()
        return dict(self.sink.stats())
