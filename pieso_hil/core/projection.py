"""The projection operator of the adaptation law (paper, Remark 2), with per-parameter bounds.

The convex set is the box ``Theta = {theta : lower_i <= theta_i <= upper_i}``; the paper's
symmetric ``(-theta_M, theta_M)`` is the case ``lower = -upper``. Both forms satisfy the paper's
condition (41), ``theta_tilde^T Gamma^-1 (Proj(tau) - tau) >= 0`` for every true theta in Theta.
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_start", "project_rate", "project_step"]


def project_rate(
    tau: np.ndarray, theta_hat: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """Continuous-time elementwise projection (42): stop a component at its bound pushing outward."""
    blocked = ((tau > 0) & (theta_hat >= upper)) | ((tau < 0) & (theta_hat <= lower))
    return np.where(blocked, 0.0, tau)


def project_step(theta_hat: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Discrete-time projection of an updated estimate onto the box, in place; returns ``theta_hat``.

    For ``theta_hat_new = clip(theta_hat + dt tau)`` the effective rate ``(theta_hat_new -
    theta_hat) / dt`` satisfies (41) with the error taken after the update.
    """
    np.maximum(theta_hat, lower, out=theta_hat)
    np.minimum(theta_hat, upper, out=theta_hat)
    return theta_hat


def check_start(
    theta0: np.ndarray, lower: np.ndarray, upper: np.ndarray, names: tuple[str, ...], who: str = ""
) -> None:
    """Raise ``ValueError`` naming the first entry of ``theta0`` outside ``[lower, upper]``: the
    projected step would put it on the bound at the first adapting step, a jump the paper's
    projection (Corollary 2: ``||Proj tau|| <= ||tau||``) never makes. ``who``: whose estimate."""
    outside = (theta0 < lower) | (theta0 > upper)
    if np.any(outside):
        i = int(np.argmax(outside))
        raise ValueError(
            f"theta0: {who}{names[i]} = {theta0[i]:g} is outside its bounds"
            f" [{lower[i]:g}, {upper[i]:g}]"
        )
