"""Gains and the sampled model: every pole where it should be, exact for the linear part."""

from __future__ import annotations

from math import comb, factorial

import numpy as np
import pytest

from pieso_hil.core.discretisation import chain_matrices, continuous_gains, discretise


@pytest.mark.parametrize("m", [2, 3, 4, 6, 8])
@pytest.mark.parametrize("bandwidth", [0.5, 5.0, 50.0, 250.0])
def test_continuous_gains_put_every_pole_at_minus_bandwidth(m: int, bandwidth: float) -> None:
    a, _, c, _ = chain_matrices(m)
    gains = continuous_gains(m, bandwidth)
    assert gains == pytest.approx([comb(m, i) * bandwidth**i for i in range(1, m + 1)])
    # repeated poles are ill-conditioned eigenvalues: compare characteristic polynomials instead
    coefficients = np.poly(a - np.outer(gains, c))
    expected = np.poly(np.full(m, -bandwidth))
    assert coefficients == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("m", [2, 3, 4, 6, 8])
@pytest.mark.parametrize("bandwidth_dt", [0.01, 0.05, 0.5, 2.5, 5.0])
def test_discrete_poles_at_exp_minus_bandwidth_dt(m: int, bandwidth_dt: float) -> None:
    dt = 0.01
    model = discretise(m, bandwidth_dt / dt, dt)
    pole = np.exp(-bandwidth_dt)
    assert model.pole == pytest.approx(pole)
    scale = dt ** np.arange(m)  # compare in time-scaled coordinates, where the entries are O(1)
    scaled = model.error_matrix * scale[:, None] / scale[None, :]
    assert np.poly(scaled) == pytest.approx(np.poly(np.full(m, pole)), abs=1e-9)


def test_sampled_chain_is_exact() -> None:
    dt, m = 0.013, 5
    model = discretise(m, 10.0, dt)
    for i in range(m):
        for j in range(m):
            expected = dt ** (j - i) / factorial(j - i) if j >= i else 0.0
            assert model.phi[i, j] == pytest.approx(expected, rel=1e-12, abs=1e-15)
    # v enters x_n: the response over dt is [.., dt^2/2, dt, 0]
    n = m - 1
    for i in range(m):
        expected = dt ** (n - i) / factorial(n - i) if i < n else 0.0
        assert model.gamma_d[i] == pytest.approx(expected, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("m", [3, 4])
def test_parabola_with_constant_disturbance_is_tracked_without_bias_at_any_dt(m: int) -> None:
    """y = a t^2 / 2 (+ a t^3 / 6 for m = 4) with delta = a: the exact sampled model has no bias."""
    from pieso_hil.core.observer import PIESO, ObserverSettings

    rng = np.random.default_rng(7)
    n, a = m - 1, 0.8
    settings = ObserverSettings(
        order=n, input_gain=0.0, bandwidth=40.0, gamma=(0.0,), lower=(-1.0,), upper=(1.0,)
    )
    observer = PIESO(settings, lambda t, x, u: (0.0,))
    t = 0.0
    for _ in range(400):
        dt = float(rng.uniform(0.004, 0.03))  # late and early ticks alike
        t += dt
        observer.step(a * t**n / factorial(n), 0.0, dt)
    truth = [a * t ** (n - i) / factorial(n - i) for i in range(n)] + [a]
    assert observer.z_hat == pytest.approx(truth, rel=1e-8)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="dt"):
        discretise(3, 5.0, 0.0)
    with pytest.raises(ValueError, match="bandwidth"):
        discretise(3, -1.0, 0.01)
    with pytest.raises(ValueError, match="at least 2"):
        chain_matrices(1)


def test_why_not_the_continuous_observer_with_y_held() -> None:
    """Integrating the continuous ESO exactly with y held biases delta_hat by ~ -bandwidth^m dt^2 / 12
    per unit ramp of y; the sampled-model observer has no such bias (see the parabola test)."""
    from scipy.linalg import expm

    m, bandwidth, dt = 3, 50.0, 0.01
    a, _, c, _ = chain_matrices(m)
    gains = continuous_gains(m, bandwidth)
    block = np.zeros((m + 1, m + 1))
    block[:m, :m] = (a - np.outer(gains, c)) * dt
    block[:m, m] = gains * dt
    exponential = expm(block)
    z = np.zeros(m)
    for k in range(3000):
        z = exponential[:m, :m] @ z + exponential[:m, m] * (k * dt)  # y = t, sampled and held
    assert z[-1] == pytest.approx(-(bandwidth**m) * dt**2 / 12, rel=0.05)
