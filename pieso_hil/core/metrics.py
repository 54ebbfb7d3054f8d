"""Figures of an identification run, computed from recorded trajectories (pure numpy)."""

from __future__ import annotations

import numpy as np

__all__ = ["fit_percent", "relative_error", "rms_last", "settling_time"]


def relative_error(theta_hat: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``||theta - theta_hat|| / ||theta||`` for each row of ``theta_hat`` (absolute if theta = 0)."""
    scale = float(np.linalg.norm(theta)) or 1.0
    return np.linalg.norm(np.atleast_2d(theta_hat) - theta, axis=1) / scale


def settling_time(t: np.ndarray, error: np.ndarray, threshold: float) -> float | None:
    """The first time after which ``error`` stays below ``threshold``; None if it ends above it."""
    above = np.flatnonzero(error >= threshold)
    if above.size == 0:
        return float(t[0])
    last = int(above[-1])
    return None if last == len(t) - 1 else float(t[last + 1])


def rms_last(t: np.ndarray, values: np.ndarray, window_s: float) -> np.ndarray:
    """RMS over the samples with ``t >= t_end - window_s`` (per column for 2-D ``values``)."""
    mask = t >= t[-1] - window_s
    return np.sqrt(np.mean(np.square(values[mask]), axis=0))


def fit_percent(measured: np.ndarray, simulated: np.ndarray) -> float:
    """Normalised fit ``100 (1 - ||v - v_sim|| / ||v - mean v||)`` (100 is perfect)."""
    spread = float(np.linalg.norm(measured - np.mean(measured)))
    if spread == 0.0:
        return float("nan")
    return 100.0 * (1.0 - float(np.linalg.norm(measured - simulated)) / spread)
