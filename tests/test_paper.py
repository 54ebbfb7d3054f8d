"""The paper's simulations (Tables 1 to 4) reproduced with the discrete observer at 100 Hz."""

from __future__ import annotations

import numpy as np
import pytest

from pieso_hil.config import ScenarioConfig, load_config
from pieso_hil.core.metrics import relative_error
from pieso_hil.offline.simulate import (
    ScenarioRun,
    run_continuous_reference,
    run_scenario,
    summarise,
)

from .conftest import CONFIGS

PAPER = CONFIGS / "paper"
_runs: dict[str, ScenarioRun] = {}


def scenario(name: str) -> ScenarioRun:
    """Each scenario is simulated once per test session."""
    if name not in _runs:
        _runs[name] = run_scenario(load_config(PAPER / f"{name}.yaml", ScenarioConfig))
    return _runs[name]


@pytest.mark.slow
def test_table2_gamma_0_1_converges_in_about_50_s() -> None:
    run = scenario("table2_gamma0.1")
    assert run.config.simulation.rate_hz == 100
    result = summarise(run)
    assert 45.0 <= result["t5"] <= 55.0  # the paper: "approximately 50 s"
    assert result["relative_error_final"] < 0.005  # at 300 s
    assert run.t[-1] == pytest.approx(300.0)


@pytest.mark.slow
def test_table2_gamma_0_5_converges_within_12_s() -> None:
    result = summarise(scenario("table2_gamma0.5"))
    assert result["t5"] < 12.0


@pytest.mark.slow
def test_table3_gamma_5_state_dependent_regressor_at_bandwidth_250() -> None:
    run = scenario("table3_gamma5")
    assert run.config.observer.bandwidth == 250 and run.config.observer.hold_off_s > 0
    result = summarise(run)
    assert not result["diverged"] and np.all(np.isfinite(run.z_hat))
    assert run.t[-1] == pytest.approx(100.0)
    assert result["theta_hat_final"] == pytest.approx([-1.0, -3.0, -3.0], rel=0.02)
    assert result["relative_error_final"] < 0.02
    assert not any(result["hit_bounds"])


@pytest.mark.slow
def test_table3_without_hold_off_diverges_at_100_hz() -> None:
    """The reason for the hold-off: peaking drives theta_hat to +-100 and the observer unstable."""
    config = load_config(PAPER / "table3_gamma5.yaml", ScenarioConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"hold_off_s": 0.0})}
    )
    run = run_scenario(config)
    at_bound = np.flatnonzero(np.any(np.abs(run.theta_hat) >= 100.0, axis=1))
    assert at_bound.size and run.t[at_bound[0]] < 1.0
    assert run.diverged_at is not None


@pytest.mark.slow
def test_table4_identifies_the_harmonic_frequency() -> None:
    run = scenario("table4_frequency")
    assert run.t[-1] == pytest.approx(400.0)
    theta_hat = run.theta_hat[-1, 0]
    assert theta_hat == pytest.approx(-4.0, rel=0.01)
    assert np.sqrt(-theta_hat) == pytest.approx(2.0, rel=0.005)  # omega_r


def test_table1_plain_eso_errors_bounded_not_vanishing_and_delta_tracked() -> None:
    run = scenario("table1_eso")
    assert np.all(run.theta_hat == 0.0)
    last = run.t >= run.t[-1] - 10.0
    state_error = np.abs(run.x - run.z_hat[:, :2])[last]
    assert state_error.max() < 0.05  # bounded
    assert np.sqrt(np.mean(state_error[:, 1] ** 2)) > 1e-3  # but not vanishing (Section 2.3)
    delta, delta_hat = run.delta[last], run.z_hat[last, -1]
    assert np.allclose(
        delta,
        [np.dot(run.config.plant.theta, [np.sin(t) ** 2, np.cos(3 * t), 1.0]) for t in run.t[last]],
    )
    assert np.sqrt(np.mean((delta_hat - delta) ** 2)) < 0.1 * np.sqrt(np.mean(delta**2))
    assert np.corrcoef(delta, delta_hat)[0, 1] > 0.98


@pytest.mark.slow
@pytest.mark.parametrize("name", ["table2_gamma0.1", "table4_frequency"])
def test_discrete_observer_ends_within_1_percent_of_the_continuous_one(name: str) -> None:
    run = scenario(name)
    t, theta_continuous = run_continuous_reference(run.config)
    assert np.array_equal(t, run.t)
    difference = relative_error(run.theta_hat[-1], theta_continuous[-1])[0]
    assert difference < 0.01
    # and all along the way, once the start's transient has passed
    along = relative_error(
        run.theta_hat[len(t) // 10 :] - theta_continuous[len(t) // 10 :] + theta_continuous[-1],
        theta_continuous[-1],
    )
    assert along.max() < 0.01


def test_continuous_reference_integration_is_converged() -> None:
    """RK4 at dt/4 agrees with RK4 at dt/16 on a short horizon: the reference is not the error."""
    config = load_config(PAPER / "table2_gamma0.5.yaml", ScenarioConfig)
    config = config.model_copy(
        update={"simulation": config.simulation.model_copy(update={"duration_s": 5.0})}
    )
    _, coarse = run_continuous_reference(config, substeps=4)
    _, fine = run_continuous_reference(config, substeps=16)
    assert np.max(np.abs(coarse - fine)) < 1e-3  # in the first samples' peaking
    assert np.max(np.abs(coarse[-100:] - fine[-100:])) < 1e-6
