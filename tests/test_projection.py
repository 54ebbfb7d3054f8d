"""The projection (Remark 2): theta_hat never leaves its bounds and (41) holds."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from pieso_hil.core.projection import project_rate, project_step

finite = st.floats(-1e3, 1e3, allow_nan=False)


@st.composite
def boxes(draw: st.DrawFn) -> tuple[np.ndarray, ...]:
    k = draw(st.integers(1, 5))
    lower = np.array([draw(st.floats(-100, 10)) for _ in range(k)])
    upper = lower + np.array([draw(st.floats(0.01, 100)) for _ in range(k)])
    inside = [
        lower + (upper - lower) * np.array([draw(st.floats(0, 1)) for _ in range(k)])
        for _ in range(2)
    ]
    tau = np.array([draw(finite) for _ in range(k)])
    gamma = np.array([draw(st.floats(0.001, 100)) for _ in range(k)])
    return lower, upper, inside[0], inside[1], tau, gamma


@given(boxes(), st.floats(1e-4, 1.0))
def test_discrete_projection_stays_in_bounds_and_satisfies_41(
    box: tuple[np.ndarray, ...], dt: float
) -> None:
    lower, upper, theta, theta_hat, tau, gamma = box
    updated = project_step(theta_hat + dt * gamma * tau, lower, upper)
    assert np.all(updated >= lower) and np.all(updated <= upper)
    rate = (updated - theta_hat) / dt
    # (41) with theta_tilde after the update: theta_tilde^T Gamma^-1 (Proj(tau) - tau) >= 0.
    # Rounding: rate cancels numbers of size |theta_hat| over dt (a few ulp of them / dt), which
    # (41) weighs by |theta_tilde| / gamma: theta_hat 17 on its bound, dt 1e-4, gamma 0.25 and
    # theta_tilde 20 round to -1.3e-9 with the projection exact
    ulp = 4 * np.finfo(float).eps * (np.abs(theta_hat) + np.abs(updated))
    rounding = float((np.abs(theta - updated) * ulp / (dt * gamma)).sum())
    assert (
        float((theta - updated) @ ((rate - gamma * tau) / gamma))
        >= -1e-9 * (1 + np.abs(tau).sum()) - rounding
    )


@given(boxes())
def test_continuous_projection_satisfies_41(box: tuple[np.ndarray, ...]) -> None:
    lower, upper, theta, theta_hat, tau, gamma = box
    # put some estimates exactly on their bounds, where (42) acts
    theta_hat = np.where(tau > 0, np.maximum(theta_hat, upper), np.minimum(theta_hat, lower))
    projected = project_rate(gamma * tau, theta_hat, lower, upper)
    assert float((theta - theta_hat) @ ((projected - gamma * tau) / gamma)) >= -1e-9
    # never pushes further outward
    assert np.all(projected[theta_hat >= upper] <= 0) and np.all(projected[theta_hat <= lower] >= 0)
