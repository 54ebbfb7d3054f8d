"""The live terminal status line (rich), drawn by its own thread; quiet when not a TTY."""

from __future__ import annotations

import sys
import threading
from typing import Any

from pieso_hil.runtime.documents import stopped_by

__all__ = ["StatusLine"]


class StatusLine:
    """Redraws one line at ``rate_hz`` from the service's latest snapshot; never touches the loop."""

    def __init__(self, mode: str = "auto", rate_hz: float = 4.0) -> None:
        self.enabled = mode == "on" or (mode == "auto" and sys.stdout.isatty())
        self.period = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rich: tuple[Any, Any] = (None, None)

    def start(self, service: Any) -> None:
        if not self.enabled:
            return
        # imported here, before the drive is enabled, not in the thread during the loop's first ticks
        from rich.console import Console
        from rich.live import Live

        self._rich = (Console, Live)
        self._thread = threading.Thread(
            target=self._work, args=(service,), name="status-line", daemon=True
        )
        self._thread.start()

    def _line(self, service: Any) -> str:
        """The loop's counts, then one row per drive (the only drive's on the same line)."""
        stats = service.clock.stats
        head = f"t {stats.ticks * stats.period_s:7.2f} s | ticks {stats.ticks} overruns {stats.overruns}"
        rows = [self._row(axis, service) for axis in service.axes]
        if len(rows) == 1:
            return f"{head} | {rows[0]}"
        return "\n".join(
            [head, *(f"  {axis.name:<12} {row}" for axis, row in zip(service.axes, rows))]
        )

    @staticmethod
    def _state(axis: Any, service: Any) -> str | None:
        """How ``axis`` stopped (None while it runs): its own stop, another drive's fault, or the
        run's end."""
        if axis.stopped is not None:
            return f"stopped: {axis.stopped}"
        if axis.zero_sent_at_stop is None:
            return None
        # as run.json's stopped_by: under stop_axis another drive's fault in the loop stopped
        # no other drive, which ran on to the run's end
        by = stopped_by(service, axis)
        if by is not None:
            return f"stopped: {by['drive']}'s fault"
        return "stopped: the run ended"

    @classmethod
    def _row(cls, axis: Any, service: Any) -> str:
        snapshot = axis.latest
        stopped = cls._state(axis, service)
        if snapshot is None:
            return "waiting for feedback" if stopped is None else stopped
        names = axis.pipeline.identification.observer.settings.parameter_names
        fit = snapshot.intervals
        if fit is None:
            theta = "  ".join(f"{n} {v:+.4g}" for n, v in zip(names, snapshot.theta_hat))
        else:  # theta_hat and the half-width of its interval at the configured level
            half_widths = fit.half_width_at(snapshot.theta_hat)
            shown = zip(names, snapshot.theta_hat, half_widths)
            theta = "  ".join(f"{n} {v:+.4g}±{h:.2g}" for n, v, h in shown)
            theta += f" ({fit.level:.0%})"
        state = snapshot.verdict if stopped is None else f"{snapshot.verdict}, {stopped}"
        # a stopped drive was sent zero (its own stop or the run's: zero_sent_at_stop)
        u = 0.0 if axis.zero_sent_at_stop else snapshot.command
        return (
            f"{theta} | u {u:+.3f} {axis.config.input_unit}"
            f" | PE {snapshot.pe_rate:.3f}/s | {state} | lost {axis.counts.lost}"
        )

    def _work(self, service: Any) -> None:
        Console, Live = self._rich
        console = Console()
        with Live(
            "", console=console, refresh_per_second=1.0 / self.period, transient=False
        ) as live:
            while not self._stop.wait(self.period):
                live.update(self._line(service))
            live.update(self._line(service))
        if not console.is_terminal:  # rich ends its last render there without a newline
            console.line()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
