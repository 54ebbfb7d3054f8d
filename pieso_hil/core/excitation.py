"""Excitation signals for identification: seeded step series, PRBS and multisine, with a ramp-in
and a position guard that turns the signal back before the state leaves its window.

Pure functions of the sample time and the measured state: no CAN, no clocks, no observer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["Excitation", "ExcitationSettings"]

Kind = Literal["steps", "prbs", "multisine", "none"]


@dataclass(frozen=True)
class ExcitationSettings:
    """What to excite with; every level is in the drive's input unit (V or Nm)."""

    kind: Kind = "steps"
    amplitude: float = 0.5  # |u| <= amplitude
    min_level_fraction: float = 0.3  # steps: |level| >= this fraction of the amplitude
    dwell_s: tuple[float, float] = (0.5, 2.0)  # steps: dwell time range; prbs: (bit time, unused)
    frequencies_hz: tuple[float, ...] = (0.1, 0.23, 0.47, 0.9, 1.7)  # multisine
    ramp_in_s: float = 1.0  # the amplitude ramps from 0 to full over this time
    seed: int = 1
    # position guard (rad): keep position + velocity * lookahead inside the window
    position_window: tuple[float, float] | None = None
    guard_lookahead_s: float = 0.5
    guard_level_fraction: float = 0.6

    def __post_init__(self) -> None:
        if not self.amplitude >= 0 or not math.isfinite(self.amplitude):
            raise ValueError(f"amplitude must be a finite number >= 0, got {self.amplitude}")
        low, high = self.dwell_s
        if not 0 < low <= high:
            raise ValueError(
                f"dwell_s must be (low, high) with 0 < low <= high, got {self.dwell_s}"
            )
        if (
            self.position_window is not None
            and not self.position_window[0] < self.position_window[1]
        ):
            raise ValueError(
                f"position_window must be (low, high) with low < high, got {self.position_window}"
            )


class Excitation:
    """The input for each new sample: ``next(t, position, velocity) -> u``.

    Steps change level only at the end of a dwell time; the guard may cut a dwell short, choosing
    a level that drives the predicted position back toward the window's centre. Seeded, so the
    same settings give the same sequence for the same measurements.
    """

    def __init__(self, settings: ExcitationSettings) -> None:
        self.settings = settings
        self._rng = np.random.default_rng(settings.seed)
        self._level = 0.0  # before scaling by the ramp-in
        self._switch_at = -math.inf
        self._guarding = 0  # -1, 0, +1: the way the guard turns the position (-1: down)
        self._prbs_state = 0x5A5 | 1
        phases = self._rng.uniform(0.0, 2.0 * math.pi, len(settings.frequencies_hz))
        self._phases = tuple(float(p) for p in phases)
        self.guard_activations = 0

    @property
    def guarding(self) -> bool:
        return self._guarding != 0

    def _ramp(self, t: float) -> float:
        ramp = self.settings.ramp_in_s
        return 1.0 if ramp <= 0 or t >= ramp else max(0.0, t / ramp)

    def _new_step(self, t: float, sign: float | None = None) -> None:
        s = self.settings
        fraction = self._rng.uniform(s.min_level_fraction, 1.0)
        if sign is None:
            sign = 1.0 if self._rng.uniform() < 0.5 else -1.0
        self._level = sign * fraction * s.amplitude
        self._switch_at = t + self._rng.uniform(*s.dwell_s)

    def _prbs_bit(self) -> float:
        # 11-bit maximal-length LFSR (x^11 + x^9 + 1): period 2047 bits
        bit = ((self._prbs_state >> 10) ^ (self._prbs_state >> 8)) & 1
        self._prbs_state = ((self._prbs_state << 1) | bit) & 0x7FF
        return 1.0 if bit else -1.0

    def _signal(self, t: float) -> float:
        s = self.settings
        if s.kind == "none" or s.amplitude == 0:
            return 0.0
        if s.kind == "multisine":
            count = len(s.frequencies_hz)
            total = sum(
                math.sin(2 * math.pi * f * t + p) for f, p in zip(s.frequencies_hz, self._phases)
            )
            return s.amplitude * total / count
        if t >= self._switch_at:
            if s.kind == "prbs":
                self._level = self._prbs_bit() * s.amplitude
                self._switch_at = t + s.dwell_s[0]
            else:
                self._new_step(t)
        return self._level

    def next(
        self,
        t: float,
        position: float,
        velocity: float,
        input_sign: Callable[[], float] | None = None,
    ) -> float:
        """The input to hold from sample time ``t`` (s) until the next sample.

        ``input_sign``: asked only while the guard acts, the sign (+1, -1, or 0 for unknown) of
        the acceleration a positive input gives, as identified so far; the guard's input turns
        the motion toward the window's centre with it, and is zero while it is 0. None: +1 (a
        positive input accelerates the position positively)."""
        s = self.settings
        u = self._signal(t) * self._ramp(t)
        if s.position_window is None:
            return u
        low, high = s.position_window
        margin = 0.1 * (high - low)
        predicted = position + velocity * s.guard_lookahead_s
        if predicted > high - margin:
            wanted = -1
        elif predicted < low + margin:
            wanted = 1
        elif low + 2 * margin < predicted < high - 2 * margin:
            wanted = 0  # well inside again: release the guard
        else:
            wanted = self._guarding  # in between: keep what we had (hysteresis)
        if wanted != self._guarding:
            self.guard_activations += wanted != 0
            self._guarding = wanted
        if not self._guarding:
            return u
        # the input that turns the motion back: a reversed encoder or motor (b < 0) needs the
        # opposite of the one that would with b > 0; of an unknown sign, none (the plant's own
        # damping slows it, and the safety window stays the hard limit)
        sign = 1.0 if input_sign is None else input_sign()
        if sign == 0.0 or not math.isfinite(sign):
            return 0.0
        direction = self._guarding * math.copysign(1.0, sign)
        if s.kind != "steps":
            return direction * s.guard_level_fraction * s.amplitude * self._ramp(t)
        if math.copysign(1.0, self._level) != direction or self._level == 0.0:
            self._new_step(t, sign=direction)  # a fresh dwell toward the centre
        return self._level * self._ramp(t)
