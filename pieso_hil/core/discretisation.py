"""The extended plant of the paper in matrices, its exact sampled model, and the observer gains.

Extended state ``z = [x1 .. xn, delta]`` (m = n + 1) of a chain of integrators (paper, eq. 8)::

    z' = A_m z + d_m v + b_m delta',      v = b u + psi theta_hat,      y = c_m^T z

Continuous gains put every pole of ``A_m - l c_m^T`` at ``-bandwidth`` (``l_i = binom(m, i)
bandwidth^i``). The discrete observer is a current estimator on the zero-order-hold model of the
same extended plant, with every pole of ``(I - L c^T) Phi`` at ``exp(-bandwidth dt)``. It is exact
for the linear part: a ramp or a parabola in ``y`` with constant ``delta`` is tracked without bias,
which integrating the continuous observer with ``y`` held is not.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from math import comb

import numpy as np
from scipy.linalg import expm

__all__ = ["DiscreteObserverModel", "chain_matrices", "continuous_gains", "discretise"]

#: sampled models kept, over every (m, bandwidth, dt) of the process
_MODELS_CACHED = 1024


def chain_matrices(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``A_m, b_m, c_m, d_m`` of the paper (Section 2.1) for ``m >= 2``."""
    if m < 2:
        raise ValueError(f"extended order m must be at least 2, got {m}")
    a = np.eye(m, k=1)
    b = np.zeros(m)
    b[-1] = 1.0
    c = np.zeros(m)
    c[0] = 1.0
    d = np.zeros(m)
    d[-2] = 1.0
    return a, b, c, d


def continuous_gains(m: int, bandwidth: float) -> np.ndarray:
    """``l_i = binom(m, i) * bandwidth^i``: all poles of ``A_m - l c_m^T`` at ``-bandwidth``."""
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0 rad/s, got {bandwidth}")
    return np.array([comb(m, i) * bandwidth**i for i in range(1, m + 1)], dtype=float)


@dataclass(frozen=True)
class DiscreteObserverModel:
    """Everything the discrete observer needs for one sample interval ``dt``.

    One step is ``z_hat <- F z_hat + G v + L y``, packed as ``stacked @ [z_hat; v; y]``, where
    ``v`` is the input term at the middle of the interval, from the state predicted by ``half``.
    """

    dt: float
    phi: np.ndarray  # (m, m) state transition exp(A_m dt)
    gamma_d: np.ndarray  # (m,) response to v held over dt
    gain: np.ndarray  # (m,) current-estimator gain L
    pole: float  # exp(-bandwidth dt), the m-fold pole of the error dynamics
    stacked: np.ndarray  # (m, m + 2) [F | G | L]
    half: np.ndarray  # (m, m + 1) [exp(A_m dt/2) | response to v over dt/2]: the midpoint predictor

    @property
    def error_matrix(self) -> np.ndarray:
        """``(I - L c^T) Phi``: the estimation error's transition over one sample."""
        return self.stacked[:, : self.phi.shape[0]]


def _zoh(a: np.ndarray, d: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold sampling of ``z' = a z + d v`` (Van Loan's block exponential)."""
    m = a.shape[0]
    block = np.zeros((m + 1, m + 1))
    block[:m, :m] = a * dt
    block[:m, m] = d * dt
    exponential = expm(block)
    return exponential[:m, :m], exponential[:m, m]


def discretise(m: int, bandwidth: float, dt: float) -> DiscreteObserverModel:
    """Sampled extended plant and the current-estimator gain with every pole at ``exp(-bandwidth dt)``.

    The gain comes from Ackermann's formula for the pair ``(Phi, c^T Phi)``, computed in the time-
    scaled coordinates ``s_i = z_i dt^(i-1)``, where the chain's transition matrix does not depend on
    ``dt`` and the observability matrix stays well conditioned up to m = 10 and beyond.

    Its arrays are read-only and shared: the process computes each ``(m, bandwidth, dt)`` once,
    whatever the number of observers (several drives of one tuning, a delay search's candidates).
    """
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"sample interval dt must be a finite number > 0 s, got {dt}")
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be > 0 rad/s, got {bandwidth}")
    return _discretise(int(m), float(bandwidth), float(dt))


@functools.lru_cache(maxsize=_MODELS_CACHED)
def _discretise(m: int, bandwidth: float, dt: float) -> DiscreteObserverModel:
    a, _, c, d = chain_matrices(m)
    phi, gamma_d = _zoh(a, d, dt)

    scale = dt ** np.arange(m)  # s = diag(scale) z
    phi_s = phi * scale[:, None] / scale[None, :]
    pole = float(np.exp(-bandwidth * dt))
    rows = [c @ phi_s]
    for _ in range(m - 1):
        rows.append(rows[-1] @ phi_s)
    observability = np.array(rows)  # [c Phi; c Phi^2; ...; c Phi^m] in scaled coordinates
    shifted = phi_s - pole * np.eye(m)
    alpha = np.linalg.matrix_power(shifted, m)  # (Phi - p I)^m
    unit = np.zeros(m)
    unit[-1] = 1.0
    gain = (alpha @ np.linalg.solve(observability, unit)) / scale

    correction = np.eye(m) - np.outer(gain, c)
    stacked = np.empty((m, m + 2))
    stacked[:, :m] = correction @ phi
    stacked[:, m] = correction @ gamma_d
    stacked[:, m + 1] = gain
    half_phi, half_gamma_d = _zoh(a, d, 0.5 * dt)
    half = np.column_stack([half_phi, half_gamma_d])
    arrays = {"phi": phi, "gamma_d": gamma_d, "gain": gain, "stacked": stacked, "half": half}
    for array in arrays.values():
        array.flags.writeable = False
    return DiscreteObserverModel(dt=float(dt), pole=pole, **arrays)
