"""A measured input delay: parallel observers for L = 0..N ticks, the one with the smallest residual.

A sample that reaches the host L ticks late ends an interval over which the drive held the command
sent L ticks before the newest. :class:`DelaySearch` runs one observer per L on the same samples
(so the one it keeps has seen every sample with the right pairing) and, after ``decide_after_s``,
compares the L by the residual of a least-squares fit of the measured acceleration (the encoder
position's second difference, free of any observer's filter lag)::

    (p[k+1] - 2 p[k] + p[k-1]) / dt^2  ~  b (u[k-L] + u[k+1-L]) / 2 + d v[k] + q + f tanh(v[k] / w)

with ``u[j]`` the command held over the interval ending at sample j when L = 0. A wrong L moves
every input change by |L - L_true| ticks: the fit misses ``b du`` there. Pure math: no clock, no CAN.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pieso_hil.core.observer import PIESO

__all__ = ["DelaySearch"]


class DelaySearch:
    """Observers for every input delay ``0..max_ticks``; :attr:`found` once ``decide_after_s`` passed."""

    def __init__(
        self,
        make_observer: Callable[[], PIESO],
        max_ticks: int,
        decide_after_s: float,
        warmup_s: float,
    ) -> None:
        if max_ticks < 1:
            raise ValueError(f"delay search needs max_ticks >= 1, got {max_ticks}")
        if not 0 <= warmup_s < decide_after_s:
            raise ValueError(
                f"delay search: need 0 <= warmup_s < decide_after_s, got {warmup_s}, {decide_after_s}"
            )
        self.observers = [make_observer() for _ in range(max_ticks + 1)]
        self.max_ticks = max_ticks
        self.decide_after_s = float(decide_after_s)
        self.warmup_s = float(warmup_s)
        self._positions: list[float] = []
        self._commands: list[
            float
        ] = []  # the newest command sent before each sample (L = 0's input)
        self._time = 0.0
        self._dt = 0.0
        self._residuals: dict[int, float] = {}
        self.found: int | None = None

    def update(self, position: float, sent: Sequence[float], dt: float) -> int | None:
        """One sample for every observer; ``sent`` holds the commands sent, newest last (the one
        before the newest is ``sent[-2]``). Returns the delay once decided, else None."""
        if self.found is not None:
            return self.found
        count = len(sent)
        for ticks, observer in enumerate(self.observers):
            observer.step(position, sent[count - 1 - ticks] if count > ticks else 0.0, dt)
        self._time += dt
        self._dt = dt
        if self._time > self.warmup_s:
            self._positions.append(position)
            self._commands.append(sent[-1] if count else 0.0)
        if self._time >= self.decide_after_s:
            self._residuals = self._fit_residuals()
            self.found = min(self._residuals, key=self._residuals.__getitem__)
            self._positions, self._commands = [], []
        return self.found

    def _fit_residuals(self) -> dict[int, float]:
        """RMS residual (rad/s^2) of the acceleration fit for every L."""
        p, c, dt = np.asarray(self._positions), np.asarray(self._commands), self._dt
        n_max = self.max_ticks
        if len(p) < n_max + 10:
            return {0: 0.0}
        k = np.arange(n_max + 1, len(p) - 1)  # samples with every input and both neighbours
        acceleration = (p[k + 1] - 2.0 * p[k] + p[k - 1]) / dt**2
        velocity = (p[k + 1] - p[k - 1]) / (2.0 * dt)
        out = {}
        for ticks in range(n_max + 1):
            u = 0.5 * (c[k - ticks] + c[k + 1 - ticks])
            x = np.column_stack([u, velocity, np.ones_like(u), np.tanh(velocity / 0.05)])
            beta, *_ = np.linalg.lstsq(x, acceleration, rcond=None)
            r = acceleration - x @ beta
            out[ticks] = float(np.sqrt(np.mean(r**2)))
        return out

    @property
    def residuals(self) -> dict[int, float]:
        """Each delay's RMS residual of the acceleration fit, rad/s^2 (the evidence; empty until decided)."""
        return dict(self._residuals)

    def as_dict(self) -> dict[str, object]:
        return {
            "found_ticks": self.found,
            "searched": [0, self.max_ticks],
            "decided_after_s": self.decide_after_s,
            "rms_residual_rad_s2": self.residuals,
        }
