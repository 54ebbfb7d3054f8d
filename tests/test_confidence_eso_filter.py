"""The confidence regression filters by the discrete observer's own filter, not a stand-in for it.

``r = delta_hat + F(psi theta_hat) = F(psi) theta`` holds only with ``F`` the filter by which the
sampled ESO turns a disturbance into ``delta_hat``. The continuous lag chain's zero-order-hold
step lags that filter by about half a sample; the difference, applied to ``psi theta_tilde``, stays
in ``r`` and pulls the window's fit towards ``theta_hat``: in proportion to how far the adaptation
still is, which no interval term covered.
"""

from __future__ import annotations

import numpy as np
import pytest

from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.confidence import Confidence, ConfidenceSettings
from pieso_hil.core.observer import PIESO, ObserverSettings
from pieso_hil.offline.emulated import identify_offline
from sim.config import load_emulator_config

DEMO = "configs/pme1r_demo.yaml"


def test_the_regression_is_exact_for_a_held_acceleration_whatever_theta_hat() -> None:
    """A double integrator whose acceleration ``b u + q`` is held over each sample (the sampled
    ESO's own model, noiseless), observed with ``theta_hat`` frozen 20 % off: the window's fit is
    the plant's ``theta`` to rounding, not a point between it and ``theta_hat``."""
    theta = np.array([25.3, -0.5])
    theta_hat = np.array([20.0, 0.0])
    settings = ObserverSettings(
        order=2,
        input_gain=0.0,
        bandwidth=10.0,
        gamma=(0.0, 0.0),
        lower=(-1e3, -1e3),
        upper=(1e3, 1e3),
    )
    observer = PIESO(settings, lambda t, x, u: (u, 1.0), theta0=theta_hat)
    confidence = Confidence(ConfidenceSettings(window_s=20.0), 3, 10.0, 2)
    rng = np.random.default_rng(4)
    dt, position, velocity, u = 0.01, 0.0, 0.0, 0.0
    for j in range(3000):
        if j % 37 == 0:
            u = float(rng.choice([-0.5, 0.5]))
        acceleration = theta[0] * u + theta[1]
        before = position
        position += velocity * dt + 0.5 * acceleration * dt**2
        velocity += acceleration * dt
        observer.step(position, u, dt)
        interval = observer.interval_evidence(before, position, u, dt)
        confidence.update(
            observer.t,
            observer.regressor_row,
            observer._theta,
            observer.total_disturbance,
            dt,
            True,
            interval,
        )
    fit = confidence.intervals
    assert fit is not None and fit.blocks == 10
    assert fit.theta_ls == pytest.approx(theta, rel=1e-7)
    assert fit.theta_low is not None and fit.theta_low == pytest.approx(theta, rel=1e-7)


def test_an_in_class_plant_of_faster_damping_and_less_gain_is_inside_its_intervals() -> None:
    """The demo's config on a stiff (in-class) link with ``b / 3`` and ``d * 3``, 60 s: the
    adaptation is still 25 to 55 % off, so ``theta_ls`` carried that share of the filters'
    mismatch (seed 2: b 0.2 % off with a t se of 0.02 %) and the intervals missed b; now every
    interval holds the truth, and the fit is the truth to the resolution term."""
    config = load_config(DEMO, RunConfig)
    config = config.model_copy(
        update={"excitation": config.excitation.model_copy(update={"seed": 2})}
    )
    params = load_emulator_config("configs/emulator/pme1r_demo.yaml").plant
    b, d, q = params.rigid_parameters()
    params = params.model_copy(update={"link_stiffness": 1e4}).with_rigid(b / 3, 3 * d, q)
    result = identify_offline(config, params, 60.0, seed=1)
    fit = result.intervals
    assert fit is not None
    truth = result.theta_true
    assert np.all(np.abs(fit.value - truth) <= fit.half_width), (fit.value, fit.half_width, truth)
    assert fit.resolution is not None
    assert np.all(np.abs(fit.theta_ls - truth) <= fit.resolution), (fit.theta_ls, truth)
