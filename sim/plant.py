"""Continuous-time plants of the paper's form, integrated between samples with the input held.

``x' = A_n x + b_n (b u + psi(t, x, u) theta)`` (paper, eq. 6): a chain of n integrators whose last
derivative is the known input term plus the linear-in-parameters disturbance. The drive holds its
input over a sample interval (zero-order hold), so :meth:`RegressorPlant.advance` integrates one
interval with ``u`` constant, by classical Runge-Kutta on substeps no longer than ``max_step``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["RegressorPlant", "rk4_interval"]

Derivative = Callable[[float, np.ndarray], np.ndarray]


def rk4_interval(
    derivative: Derivative, t: float, x: np.ndarray, dt: float, max_step: float
) -> np.ndarray:
    """Integrate ``x' = derivative(t, x)`` from ``t`` over ``dt`` with RK4 on equal substeps <= max_step."""
    steps = max(1, math.ceil(dt / max_step - 1e-9))
    h = dt / steps
    for i in range(steps):
        ti = t + i * h
        k1 = derivative(ti, x)
        k2 = derivative(ti + 0.5 * h, x + (0.5 * h) * k1)
        k3 = derivative(ti + 0.5 * h, x + (0.5 * h) * k2)
        k4 = derivative(ti + h, x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


class RegressorPlant:
    """The nominal plant (6) with known ``theta``; ``regressor(t, x, u)`` returns psi's k entries."""

    def __init__(
        self,
        order: int,
        input_gain: float,
        theta: ArrayLike,
        regressor: Callable[[float, ArrayLike, float], Sequence[float]],
        max_step: float = 1e-3,
    ) -> None:
        if order < 1:
            raise ValueError(f"order must be >= 1, got {order}")
        if not max_step > 0:
            raise ValueError(f"max_step must be > 0 s, got {max_step}")
        self.order = order
        self.input_gain = float(input_gain)
        self.theta = np.asarray(theta, dtype=float)
        self.regressor = regressor
        self.max_step = float(max_step)

    def disturbance(self, t: float, x: ArrayLike, u: float) -> float:
        """``Delta = psi(t, x, u) theta``: the part of ``x_n'`` the model leaves to identification."""
        return float(np.dot(self.regressor(t, x, u), self.theta))

    def derivative(self, t: float, x: np.ndarray, u: float) -> np.ndarray:
        dx = np.empty_like(x)
        dx[:-1] = x[1:]
        dx[-1] = self.input_gain * u + self.disturbance(t, x, u)
        return dx

    def advance(self, t: float, x: np.ndarray, u: float, dt: float) -> np.ndarray:
        """The state at ``t + dt`` from ``x`` at ``t`` with ``u`` held over the interval."""
        return rk4_interval(
            lambda ti, xi: self.derivative(ti, xi, u),
            t,
            np.asarray(x, dtype=float),
            dt,
            self.max_step,
        )
