"""Excitation that finds its amplitude (``excitation.amplitude: auto``).

On an unknown drive the input that excites it well is not known: too small and friction and
quantisation hide the response, too large and the position guard or the safety bounds take over.
:class:`AmplitudeSearch` starts small and, every ``interval_s``, grows the amplitude by ``growth``
until the excitation rate (the slowest adaptation rate of the window, 1/s:
:class:`pieso_hil.core.identification.ExcitationMonitor`) reaches its target. With the normalized
adaptation law that rate peaks at a moderate amplitude (larger inputs drown the constant
regressor's direction); a growth after which the rate fell steps back to the level before and
stops there. It never exceeds ``limit`` (``safety.max_command``), and when the position guard turns
the signal back twice within an interval it lowers the amplitude by ``backoff`` and grows no more
above that.

Pure: the sample time, the measured rate and the guard's count in, an amplitude out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["AmplitudeSearch", "AmplitudeSearchSettings", "SearchState"]

SearchState = Literal["searching", "reached", "peak", "limit", "guard", "held"]

#: guard turns within one interval that make it back off (one alone is a random walk's drift)
GUARD_TURNS = 2
#: a growth must raise the rate by this share to go on (the rate is measured, so noisy)
MIN_GAIN = 0.1
#: backing off never goes below this share of the first amplitude
MIN_START_SHARE = 0.25
#: the steps kept for the results (a guard that keeps turning the signal back adds one an interval)
MAX_RECORDED_STEPS = 50


@dataclass(frozen=True)
class AmplitudeSearchSettings:
    """Levels in the drive's input unit (V or Nm)."""

    start: float  # the first amplitude
    limit: float  # never above (safety.max_command)
    target_rate_per_s: float  # the excitation rate to reach, 1/s
    growth: float = 2.0  # factor a step up
    backoff: float = 0.7  # factor when the guard turns the signal back
    interval_s: float = 10.0  # s at each amplitude before the next decision (the rate's window)

    def __post_init__(self) -> None:
        checks = (
            ("start", 0 < self.start <= self.limit, f"in (0, limit {self.limit:g}]"),
            ("limit", math.isfinite(self.limit) and self.limit > 0, "a finite number > 0"),
            ("target_rate_per_s", self.target_rate_per_s > 0, "> 0 1/s"),
            ("growth", 1 < self.growth <= 10, "in (1, 10]"),
            ("backoff", 0 < self.backoff < 1, "in (0, 1)"),
            ("interval_s", self.interval_s > 0, "> 0 s"),
        )
        for name, ok, allowed in checks:
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"amplitude search: {name} must be {allowed}, got {value}")


class AmplitudeSearch:
    """The amplitude to excite with now: :meth:`update` once a decision, :attr:`amplitude`."""

    def __init__(self, settings: AmplitudeSearchSettings) -> None:
        self.settings = settings
        self.amplitude = settings.start
        self.state: SearchState = "searching"
        self.reached_at_s: float | None = None  # when the rate first reached its target
        self.steps: list[dict[str, Any]] = [
            {"t_s": 0.0, "amplitude": settings.start, "rate_per_s": None, "why": "start"}
        ]
        self._ceiling = settings.limit
        self._next_at = settings.interval_s
        self._guards_at_interval_start = 0
        self._previous: tuple[float, float] | None = None  # (amplitude, rate) of the level before

    def update(self, t: float, rate: float, guard_activations: int) -> float:
        """The amplitude for sample time ``t`` (s), given the excitation ``rate`` (1/s) and how many
        times the position guard has turned the signal back so far."""
        s = self.settings
        if (
            self.state != "held"
            and guard_activations - self._guards_at_interval_start >= GUARD_TURNS
        ):
            # the guard is steering, not the excitation: lower it, and grow no more above that
            lowered = max(self.amplitude * s.backoff, MIN_START_SHARE * s.start)
            self._ceiling = min(self._ceiling, lowered)
            self._set(t, lowered, rate, "the position guard turned the signal back")
            self.state = "guard"
            self._next_at = t + s.interval_s
            self._guards_at_interval_start = guard_activations
        if t < self._next_at:
            return self.amplitude
        self._next_at = t + s.interval_s
        self._guards_at_interval_start = guard_activations
        if self.state != "searching":
            return self.amplitude
        previous = self._previous
        if rate >= s.target_rate_per_s:
            self.state, self.reached_at_s = "reached", t
            self._record(t, self.amplitude, rate, "the excitation rate reached its target")
        elif previous is not None and rate < (1.0 + MIN_GAIN) * previous[1]:
            # the normalized law's rate peaks: past it a larger input only drowns the constant
            # direction; within MIN_GAIN of the level before, the larger keeps its better SNR
            if rate < (1.0 - MIN_GAIN) * previous[1]:
                self._set(t, previous[0], rate, "the rate fell after the last growth: back")
            else:
                self._record(t, self.amplitude, rate, "the last growth did not raise the rate")
            self.state = "peak"
        elif self.amplitude >= self._ceiling:
            self.state = "limit"
            self._record(t, self.amplitude, rate, "at safety.max_command")
        else:
            self._previous = (self.amplitude, rate)
            self._set(t, min(self._ceiling, self.amplitude * s.growth), rate, "grow")
        return self.amplitude

    def hold(self, t: float, amplitude: float) -> None:
        """A user set the amplitude (remote control): the search stops and keeps it."""
        self._set(t, amplitude, None, "set by remote control")
        self.state = "held"

    def _set(self, t: float, amplitude: float, rate: float | None, why: str) -> None:
        self.amplitude = amplitude
        self._record(t, amplitude, rate, why)

    def _record(self, t: float, amplitude: float, rate: float | None, why: str) -> None:
        if len(self.steps) < MAX_RECORDED_STEPS:
            self.steps.append({"t_s": t, "amplitude": amplitude, "rate_per_s": rate, "why": why})

    def as_dict(self) -> dict[str, Any]:
        s = self.settings
        return {
            "state": self.state,
            "amplitude": self.amplitude,
            "start": s.start,
            "limit": s.limit,
            "target_rate_per_s": s.target_rate_per_s,
            "reached_at_s": self.reached_at_s,
            "steps": list(self.steps),
        }
