"""The Rerun dashboard of a replay: the live run's sink and layout, one tick per processed sample.

A replay runs as fast as it can; each processed sample is offered to
:class:`~pieso_hil.sinks.rerun.sink.RerunSink` as the live loop offers a tick (tick = the
sample's index, time = tick x the run's loop period), so the dashboard, its chunking and its
run.rrd are the live run's. Offline nothing must be dropped: the replay waits for the sink's
worker when its hand-off is nearly full (the live loop never waits; it counts drops).
"""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from pieso_hil.config import RunConfig
from pieso_hil.core.pipeline import TickRecord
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

    def sample(self, pipeline: Any, compute_s: float) -> None:
        """Offer the pipeline's state after one sample (``compute_s``: what it took, s)."""
        if self.sink is None:  # the replay builds the pipeline: open at its first sample
            from pieso_hil.sinks.rerun.sink import RerunSink

            self.pipeline = pipeline
            sink = RerunSink(self.rerun, self)
            sink.open()
            self.sink = sink
        stats = self.clock.stats
        while self.sink.backlog >= self.sink.capacity - 1:
            time.sleep(0.002)  # offline: wait for the worker rather than drop
        snapshot = pipeline.identification.snapshot(pipeline.command)
        self.sink.offer(TickRecord(stats.ticks, stats.ticks * stats.period_s, 0.0, snapshot))
        stats.record(0.0, compute_s)  # as the loop's clock: the tick's row, then its count
        stats.ticks += 1
        stats.ticks_run += 1

    def close(self) -> dict[str, Any] | None:
        """Flush and close the sink; its figures for run.json (None if no sample came)."""
        if self.sink is None:
            return None
        self.sink.close()
        return dict(self.sink.stats())
