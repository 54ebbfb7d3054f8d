"""The identified plant as a model to simulate: ``x' = A_n x + b_n (b u + psi(t, x, u) theta_hat)``.

Where psi is affine in the state and the input and does not depend on time (``u``, ``x1``..``xn``,
``1``: the drive model of the paper's Section 5), the model is linear and is advanced exactly over
each held-input interval by the matrix exponential (scipy), one product per sample. Otherwise
(``tanh(x2/0.02)``, ``sin(t)``) it is integrated by classical Runge-Kutta on substeps no longer than
``max_step``. The core's own model: it borrows nothing of the emulator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

__all__ = ["IdentifiedModel"]

#: relative mismatch below which the probed regressor counts as affine
_AFFINE_TOLERANCE = 1e-9


class IdentifiedModel:
    """The identified plant of ``order`` n with parameters ``theta_hat``; see the module docstring."""

    def __init__(
        self,
        regressor: Callable[[float, ArrayLike, float], Sequence[float]],
        order: int,
        input_gain: float,
        theta_hat: ArrayLike,
        max_step: float = 1e-3,
    ) -> None:
        if order < 1:
            raise ValueError(f"order must be >= 1, got {order}")
        self.regressor = regressor
        self.order = order
        self.input_gain = float(input_gain)
        self.theta_hat = np.asarray(theta_hat, dtype=float)
        self.max_step = float(max_step)
        self._affine = self._affine_form()
        self._transitions: dict[float, np.ndarray] = {}

    @property
    def linear(self) -> bool:
        """Whether the model is advanced exactly (affine psi, no time dependence)."""
        return self._affine is not None

    def _last_row(self, t: float, x: np.ndarray, u: float) -> float:
        return self.input_gain * u + float(np.dot(self.regressor(t, x, u), self.theta_hat))

    def _affine_form(self) -> np.ndarray | None:
        """``[a_1 .. a_n, b, c]`` with ``x_n' = a x + b u + c``, if probing shows psi affine; else None."""
        n = self.order
        zero = np.zeros(n)
        try:
            c = self._last_row(0.0, zero, 0.0)
            a = [self._last_row(0.0, np.eye(n)[i], 0.0) - c for i in range(n)]
            b = self._last_row(0.0, zero, 1.0) - c
            coefficients = np.array([*a, b, c])
            rng = np.random.default_rng(0)  # fixed probes: the same answer every time
            for _ in range(4):
                x, u, t = (
                    rng.normal(0.0, 3.0, n),
                    float(rng.normal(0.0, 3.0)),
                    float(rng.uniform(0.0, 100.0)),
                )
                expected = float(np.dot(coefficients[:n], x)) + coefficients[n] * u + c
                got = self._last_row(t, x, u)
                if not math.isclose(
                    got,
                    expected,
                    rel_tol=_AFFINE_TOLERANCE,
                    abs_tol=_AFFINE_TOLERANCE * (1 + abs(expected)),
                ):
                    return None
        except (ArithmeticError, ValueError):
            return None
        return coefficients if np.all(np.isfinite(coefficients)) else None

    def _transition(self, dt: float) -> np.ndarray:
        """exp(M dt) of the augmented system [x; u; 1]' = M [x; u; 1] (u and 1 held)."""
        cached = self._transitions.get(dt)
        if cached is None:
            assert self._affine is not None
            n = self.order
            m = np.zeros((n + 2, n + 2))
            m[: n - 1, 1:n] = np.eye(n - 1)
            m[n - 1, :] = self._affine
            cached = expm(m * dt)[:n]
            if len(self._transitions) < 4096:  # sample intervals repeat; a jittery clock's need not
                self._transitions[dt] = cached
        return cached

    def advance(self, t: float, x: np.ndarray, u: float, dt: float) -> np.ndarray:
        """The state at ``t + dt`` from ``x`` at ``t`` with ``u`` held over the interval."""
        if self._affine is not None:
            return self._transition(dt) @ np.concatenate((x, (u, 1.0)))
        steps = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / steps
        for i in range(steps):
            ti = t + i * h
            k1 = self._derivative(ti, x, u)
            k2 = self._derivative(ti + 0.5 * h, x + (0.5 * h) * k1, u)
            k3 = self._derivative(ti + 0.5 * h, x + (0.5 * h) * k2, u)
            k4 = self._derivative(ti + h, x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def _derivative(self, t: float, x: np.ndarray, u: float) -> np.ndarray:
        dx = np.empty_like(x)
        dx[:-1] = x[1:]
        dx[-1] = self._last_row(t, x, u)
        return dx
