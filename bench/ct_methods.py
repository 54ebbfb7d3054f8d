"""Textbook continuous-time identification of x'' = b u + d x' + q from sampled data (the peers).

Two methods from the continuous-time identification literature (Garnier and Wang, *Identification
of Continuous-time Models from Sampled Data*, 2008; the CONTSID toolbox):

- :func:`svf_rls`: least squares on state-variable-filtered signals (LSSVF), solved recursively
  (online). Input, measured position and the constant regressor pass through the same filter
  ``F(s) = lam^n / (s + lam)^n``; its states are ``F x, p F x, ..., p^(n-1) F x``, so the filtered
  derivatives come without differentiating the measurement. The interval is the textbook
  ``sigma^2 P``, which assumes a white equation error: here it is coloured (``F A(p)`` applied to
  the measurement noise) and the regressor ``p F x`` carries the noise too, so it is too narrow.
- :func:`srivc`: the simplified refined instrumental variable method for continuous-time models
  (Young and Jakeman 1980; Young, Garnier and Gilson 2008), batch. Iterated: the prefilter is
  ``1 / A_hat(s)`` of the last estimate, the instruments come from the auxiliary model's noise-free
  output. Its covariance ``sigma^2 [sum zeta zeta^T]^-1`` is asymptotically right for white noise
  on the measured output (the optimal prefilter makes the filtered equation error that noise).

Conventions (as ``bench.peers.Recording``): samples every ``dt`` s from rest at ``t = 0``;
``u[j]`` is the input held over ``(t[j-1], t[j]]`` (``u[0]`` unused); ``y`` the measured position
(rad). Parameters ``theta = (b, d, q)`` in rad/s^2/V, 1/s, rad/s^2. Pure numpy/scipy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.linalg import expm
from scipy.signal import lfilter, ss2tf
from scipy.stats import norm
from scipy.stats import t as student_t

__all__ = [
    "CtEstimate",
    "batch_means_covariance",
    "covers",
    "filtered",
    "relative_half_width",
    "srivc",
    "svf_rls",
]

Hold = Literal["zoh", "foh"]


@dataclass(frozen=True)
class CtEstimate:
    """A final estimate with its interval; ``history`` one row per sample for online methods."""

    theta: np.ndarray  # (b, d, q)
    half_width: np.ndarray  # at ``level``, same units
    level: float
    sigma2: float  # residual variance the covariance uses
    covariance: np.ndarray  # 3 x 3
    history: np.ndarray | None = None  # (samples, 3), online methods only
    iterations: int = 0  # SRIVC iterations to convergence
    # SVF-LS only: the same estimate's interval from a batch-means (HAC) covariance, Student t
    hac_half_width: np.ndarray | None = None


def filtered(
    denominator: np.ndarray, gain: float, signal: np.ndarray, dt: float, hold: Hold
) -> np.ndarray:
    """``p^i gain / D(p) signal`` for ``i = 0 .. n`` (columns), from zero state at ``t[0]``.

    ``denominator`` is the monic ``D(s) = s^n + a_1 s^(n-1) + ... + a_n`` (highest power first).
    ``hold`` says how the signal moves between samples, so the discretisation is exact for it:
    ``"zoh"`` for the held input (``signal[j]`` over ``(t[j-1], t[j]]``), ``"foh"`` for a sampled
    continuous signal (linear between samples; far closer than zero-order hold for a smooth
    position). Column ``n`` (the highest derivative) has the direct term ``gain * signal``.
    """
    a = np.asarray(denominator, dtype=float)[1:]
    n = len(a)
    # controllable canonical form: states x_f, p x_f, ..., p^(n-1) x_f
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -a[::-1]
    B = np.zeros((n, 1))
    B[-1, 0] = gain
    # one matrix exponential gives Phi, int Phi and the ramp's integral (first-order hold)
    big = np.zeros((n + 2, n + 2))
    big[:n, :n] = A * dt
    big[:n, n : n + 1] = B * dt
    big[n, n + 1] = 1.0
    e = expm(big)
    phi, gamma0, gamma1 = e[:n, :n], e[:n, n : n + 1], e[:n, n + 1 : n + 2]
    # x[j] = Phi x[j-1] + g_prev s[j-1] + g_now s[j]
    if hold == "zoh":
        g_prev, g_now = np.zeros((n, 1)), gamma0
    else:
        g_prev, g_now = gamma0 - gamma1, gamma1
    # with xi[j] = x[j] - g_now s[j]: xi[j+1] = Phi xi[j] + (Phi g_now + g_prev) s[j]
    c = np.vstack([np.eye(n), -a[::-1][None, :]])
    d = np.zeros((n + 1, 1))
    d[n, 0] = gain
    c_out, d_out = c, c @ g_now + d
    s = np.asarray(signal, dtype=float)
    out = np.empty((len(s), n + 1))
    for i in range(n + 1):
        num, den = ss2tf(phi, phi @ g_now + g_prev, c_out[i : i + 1], d_out[i : i + 1])
        out[:, i] = lfilter(num[0], den, s)
    return out


def _regression(
    denominator: np.ndarray, gain: float, rec_u: np.ndarray, y: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Filtered ``(u_f, 1_f, y-derivatives)`` and the regressor ``[u_f, p y_f, 1_f]``."""
    one = np.ones_like(rec_u)
    one[0] = 0.0  # the constant acts from t = 0: over (t[0], t[1]] onwards
    u_f = filtered(denominator, gain, rec_u, dt, "zoh")
    one_f = filtered(denominator, gain, one, dt, "zoh")
    y_f = filtered(denominator, gain, y, dt, "foh")
    phi = np.column_stack([u_f[:, 0], y_f[:, 1], one_f[:, 0]])
    return u_f, one_f, y_f, phi


def _half_width(covariance: np.ndarray, level: float) -> np.ndarray:
    return float(norm.ppf(0.5 + 0.5 * level)) * np.sqrt(np.maximum(np.diag(covariance), 0.0))


def batch_means_covariance(
    phi: np.ndarray, residual: np.ndarray, block: int, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(covariance, half_width)`` of a least-squares fit with a coloured residual.

    The sandwich ``H^-1 Omega H^-1`` with ``Omega = J / (J - k) sum_j G_j G_j^T`` from the score
    sums ``G_j`` of ``J`` blocks of ``block`` samples (much longer than the residual's correlation
    time), Student t with ``J - k`` degrees of freedom: the estimator pieso_hil.core.confidence
    uses for the PIESO (docs/confidence.md), here on the peer's own regression.
    """
    k = phi.shape[1]
    blocks = len(residual) // block
    if blocks <= k:
        raise ValueError(f"{blocks} blocks of {block} samples cannot carry {k} parameters")
    used = blocks * block
    scores = (phi[:used] * residual[:used, None]).reshape(blocks, block, k).sum(axis=1)
    omega = scores.T @ scores * (blocks / (blocks - k))
    inverse = np.linalg.inv(phi.T @ phi)
    covariance = inverse @ omega @ inverse
    quantile = float(student_t.ppf(0.5 + 0.5 * level, blocks - k))
    return covariance, quantile * np.sqrt(np.maximum(np.diag(covariance), 0.0))


def svf_rls(
    u: np.ndarray,
    y: np.ndarray,
    dt: float,
    bandwidth: float = 10.0,
    order: int = 3,
    forgetting: float = 1.0,
    level: float = 0.95,
    initial_covariance: float = 1e6,
    block_s: float = 2.0,
) -> CtEstimate:
    """Recursive LSSVF: ``p^2 F y = b F u + d p F y + q F 1``, ``F = (lam / (s + lam))^order``.

    ``bandwidth`` (lam, rad/s) should sit near the plant's band; ``order`` >= 2 (3: the filtered
    second derivative has no direct term of the measurement). The filters are causal, so computing
    them for the whole record first and then running the recursion sample by sample is the online
    method. Interval: ``theta_i +- z sqrt(sigma^2 P_ii)`` with ``sigma^2`` the final residual
    variance (about right only without forgetting and for a white equation error). Beside it,
    ``hac_half_width``: the batch-means interval with blocks of ``block_s`` s (the PIESO's default),
    which allows for the equation error's colour but not for the noisy regressor's bias.
    """
    if order < 2:
        raise ValueError("the filter needs order >= 2 for the second derivative")
    y = np.asarray(y, dtype=float) - y[0]  # from rest: zero initial conditions
    denominator = np.poly(np.full(order, -bandwidth))
    _, _, y_f, phi = _regression(denominator, bandwidth**order, u, y, dt)
    target = y_f[:, 2]
    theta = np.zeros(3)
    covariance = np.eye(3) * initial_covariance
    history = np.zeros((len(y), 3))
    for j in range(1, len(y)):
        row = phi[j]
        p_row = covariance @ row
        gain = p_row / (forgetting + row @ p_row)
        theta = theta + gain * (target[j] - row @ theta)
        covariance = (covariance - np.outer(gain, p_row)) / forgetting
        history[j] = theta
    residual = target[1:] - phi[1:] @ theta
    sigma2 = float(residual @ residual / (len(residual) - 3))
    cov = sigma2 * covariance
    block = int(round(block_s / dt))
    hac = None
    if len(residual) // block > 3:  # a short record has too few blocks for Omega
        _, hac = batch_means_covariance(phi[1:], residual, block, level)
    return CtEstimate(theta, _half_width(cov, level), level, sigma2, cov, history, 0, hac)


def srivc(
    u: np.ndarray,
    y: np.ndarray,
    dt: float,
    bandwidth: float = 10.0,
    level: float = 0.95,
    iterations: int = 30,
    tolerance: float = 1e-9,
) -> CtEstimate:
    """SRIVC for ``y = (b u + q) / (s (s - d))`` with white noise on ``y`` (position, rad).

    Iteration 0 is LSSVF with ``(lam / (s + lam))^2`` (``bandwidth`` = lam, rad/s), as the CONTSID
    toolbox starts it. Each further iteration filters ``u``, ``1`` and ``y`` by ``1 / A_hat(s)``,
    ``A_hat(s) = s^2 - d_hat s`` (the integrator is kept: the record is finite and starts at
    rest), simulates the auxiliary model ``x_hat = (b_hat u + q_hat) / A_hat`` and solves the IV
    equations ``sum zeta phi^T theta = sum zeta p^2 y_f`` with ``zeta = [u_f, p x_hat_f, 1_f]``,
    until the relative change is below ``tolerance``. Covariance ``sigma^2 [sum zeta zeta^T]^-1``,
    ``sigma^2`` the variance of ``y - x_hat`` (Young's SRIVC estimate); normal quantile.
    """
    y = np.asarray(y, dtype=float) - y[0]
    denominator = np.poly(np.full(2, -bandwidth))
    _, _, y_f, phi = _regression(denominator, bandwidth**2, u, y, dt)
    theta = np.linalg.lstsq(phi[1:], y_f[1:, 2], rcond=None)[0]
    done = 0
    zeta = phi
    for iteration in range(1, iterations + 1):
        done = iteration
        # a stable prefilter: an estimate d_hat >= 0 is reflected (the usual SRIVC safeguard)
        d_hat = -abs(theta[1]) if theta[1] != 0 else -1e-6
        a_hat = np.array([1.0, -d_hat, 0.0])
        u_f, one_f, y_f, phi = _regression(a_hat, 1.0, u, y, dt)
        x_hat = theta[0] * u_f[:, 0] + theta[2] * one_f[:, 0]  # auxiliary model's output
        x_f = filtered(a_hat, 1.0, x_hat, dt, "foh")
        zeta = np.column_stack([u_f[:, 0], x_f[:, 1], one_f[:, 0]])
        new = np.linalg.solve(zeta.T @ phi, zeta.T @ y_f[:, 2])
        change = float(np.linalg.norm(new - theta) / np.linalg.norm(new))
        theta = new
        if change < tolerance:
            break
    u_f, one_f, _, _ = _regression(np.array([1.0, -theta[1], 0.0]), 1.0, u, y, dt)
    x_hat = theta[0] * u_f[:, 0] + theta[2] * one_f[:, 0]
    error = y - x_hat
    sigma2 = float(error @ error / (len(y) - 3))
    cov = sigma2 * np.linalg.inv(zeta.T @ zeta)
    return CtEstimate(theta, _half_width(cov, level), level, sigma2, cov, None, done)


def relative_half_width(estimate: CtEstimate, theta_true: np.ndarray) -> float:
    """``||h|| / ||theta||``: the interval's size on the error's scale (dimensionless)."""
    return float(np.linalg.norm(estimate.half_width) / np.linalg.norm(theta_true))


def covers(estimate: CtEstimate, theta_true: np.ndarray) -> np.ndarray:
    """Per parameter: does the interval hold the true value?"""
    return np.abs(estimate.theta - theta_true) <= estimate.half_width
