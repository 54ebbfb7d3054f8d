"""Validation of an identified model on recorded data, as in the paper's Fig. 12.

The model ``x' = A_n x + b_n (b u + psi(t, x, u) theta_hat)`` is simulated from the measured state at
the start of the window with the recorded inputs held over each interval; the fit of velocity and
position is ``100 (1 - ||v - v_sim|| / ||v - mean v||)`` (100 % is perfect, 0 % is no better than
the mean, negative is worse).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from pieso_hil.core.identified_model import IdentifiedModel
from pieso_hil.core.metrics import fit_percent

__all__ = ["validate_model"]


def validate_model(
    regressor: Callable[[float, ArrayLike, float], Sequence[float]],
    order: int,
    input_gain: float,
    theta_hat: ArrayLike,
    t: np.ndarray,
    u_held: np.ndarray,
    position: np.ndarray,
    velocity: np.ndarray | None,
    x0: ArrayLike,
) -> dict[str, Any]:
    """Simulate the identified model over the samples ``t`` and compare with the measurements.

    ``u_held[j]`` is the input held over the interval that ends at ``t[j]`` (``u_held[0]`` unused);
    ``x0`` is the state at ``t[0]`` (measured position and velocity, estimates beyond those).
    """
    if len(t) < 3:
        return {"samples": int(len(t)), "velocity_fit_percent": None, "position_fit_percent": None}
    model = IdentifiedModel(regressor, order, input_gain, theta_hat)
    x = np.asarray(x0, dtype=float)
    simulated = np.empty((len(t), order))
    simulated[0] = x
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(1, len(t)):
            x = model.advance(float(t[j - 1]), x, float(u_held[j]), float(t[j] - t[j - 1]))
            simulated[j] = x
    finite = bool(np.all(np.isfinite(simulated)))
    result: dict[str, Any] = {
        "window_s": float(t[-1] - t[0]),
        "samples": int(len(t)),
        "position_fit_percent": fit_percent(position, simulated[:, 0]) if finite else None,
        "velocity_fit_percent": None,
    }
    if velocity is not None and order >= 2 and finite:
        result["velocity_fit_percent"] = fit_percent(velocity, simulated[:, 1])
    return result
