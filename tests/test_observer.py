"""The discrete PIESO's contract: adaptation switches, input checks, measured dt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pieso_hil.core.formula import compile_vector
from pieso_hil.core.observer import PIESO, ObserverSettings
from sim.plant import RegressorPlant


def _settings(**overrides: object) -> ObserverSettings:
    values: dict[str, object] = dict(
        order=2,
        input_gain=1.0,
        bandwidth=50.0,
        gamma=(0.5, 0.5, 0.5),
        lower=(-100.0,) * 3,
        upper=(100.0,) * 3,
    )
    values.update(overrides)
    return ObserverSettings(**values)  # type: ignore[arg-type]


REGRESSOR = compile_vector(["sin(t)**2", "cos(3*t)", "1"], 2, "psi")
THETA = (2.0, 3.0, 4.0)


def _run(
    observer: PIESO, seconds: float, dt: float = 0.01, jitter: float = 0.0, seed: int = 1
) -> None:
    plant = RegressorPlant(2, 1.0, THETA, REGRESSOR)
    rng = np.random.default_rng(seed)
    x, t = np.array([1.0, 1.0]), 0.0
    while t < seconds:
        step = dt * (1.0 + jitter * rng.uniform(-1, 1)) if jitter else dt
        u = math.sin(t)
        x = plant.advance(t, x, u, step)
        t += step
        observer.step(float(x[0]), u, step)


def test_gamma_zero_is_the_plain_eso() -> None:
    observer = PIESO(_settings(gamma=(0.0, 0.0, 0.0)), REGRESSOR)
    _run(observer, 5.0)
    assert observer.theta_hat == pytest.approx([0, 0, 0], abs=0)


def test_hold_off_then_adaptation() -> None:
    observer = PIESO(_settings(hold_off_s=2.0), REGRESSOR)
    _run(observer, 1.99)
    assert np.all(observer.theta_hat == 0.0) and not observer.adapting
    _run(observer, 0.5)  # the plant restarts but the observer's clock goes on past 2 s
    assert observer.adapting and np.any(observer.theta_hat != 0.0)


def test_freeze_and_resume() -> None:
    observer = PIESO(_settings(), REGRESSOR)
    _run(observer, 1.0)
    observer.freeze()
    held = observer.theta_hat
    _run(observer, 1.0)
    assert np.array_equal(observer.theta_hat, held)
    observer.resume()
    _run(observer, 0.2)
    assert not np.array_equal(observer.theta_hat, held)


@pytest.mark.parametrize(
    ("y", "u", "dt"),
    [
        (0.0, 0.0, 0.0),
        (0.0, 0.0, -0.01),
        (math.nan, 0.0, 0.01),
        (0.0, math.inf, 0.01),
        (0.0, 0.0, math.nan),
    ],
)
def test_bad_samples_are_refused_and_change_nothing(y: float, u: float, dt: float) -> None:
    observer = PIESO(_settings(), REGRESSOR)
    _run(observer, 0.3)
    before = (observer.z_hat, observer.theta_hat, observer.t, observer.steps)
    with pytest.raises(ValueError):
        observer.step(y, u, dt)
    after = (observer.z_hat, observer.theta_hat, observer.t, observer.steps)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))


@pytest.mark.slow
def test_jittered_sampling_identifies_as_well_as_regular() -> None:
    """Each sample brings its own dt: late and early ticks are modelled, not assumed away."""
    # the hold-off keeps the start's peaking out of theta_hat, so both runs converge alike
    regular, jittered = (
        PIESO(_settings(hold_off_s=0.2), REGRESSOR),
        PIESO(_settings(hold_off_s=0.2), REGRESSOR),
    )
    _run(regular, 40.0)
    _run(jittered, 40.0, jitter=0.6)
    for observer in (regular, jittered):
        assert np.linalg.norm(observer.theta_hat - THETA) / np.linalg.norm(THETA) < 0.02
    assert np.linalg.norm(jittered.theta_hat - regular.theta_hat) / np.linalg.norm(THETA) < 0.001
    assert len(jittered._models) <= 64  # the model cache is bounded


def test_projection_bounds_hold_in_the_observer() -> None:
    observer = PIESO(
        _settings(lower=(0.0, 0.0, 0.0), upper=(1.0, 1.0, 1.0), gamma=(50.0, 50.0, 50.0)), REGRESSOR
    )
    _run(observer, 3.0)
    assert np.all(observer.theta_hat >= 0.0) and np.all(observer.theta_hat <= 1.0)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"bandwidth": -1.0}, "bandwidth"),
        ({"gamma": (-1.0, 0.0, 0.0)}, "gamma"),
        ({"lower": (1.0,) * 3, "upper": (1.0,) * 3}, "lower bound"),
        ({"lower": (0.0,) * 2}, "same length"),
        ({"hold_off_s": -1.0}, "hold_off_s"),
    ],
)
def test_bad_settings(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _settings(**overrides)


def test_initial_state_shapes() -> None:
    with pytest.raises(ValueError, match="z0"):
        PIESO(_settings(), REGRESSOR, z0=[0.0, 0.0])
    with pytest.raises(ValueError, match="theta0"):
        PIESO(_settings(), REGRESSOR, theta0=[0.0])


def _identified_then_gap(
    gap_s: float, max_interval_s: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The demo's pipeline on the PME1R physics for 60 s, then no sample for ``gap_s`` s (the drive
    holds its input), then 2 s more: theta_hat before, right after and 2 s after the gap."""
    from pieso_hil.config import RunConfig, load_config
    from pieso_hil.runtime.wiring import build_pipeline
    from sim.pme1r import PME1RPhysics

    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"max_interval_s": max_interval_s})}
    )
    pipeline = build_pipeline(config)
    observer = pipeline.identification.observer
    physics, t, dt = PME1RPhysics(seed=1), 0.0, 0.01

    def sample(interval: float | None) -> None:
        position, velocity = physics.measure()
        pipeline.observe(t, position, velocity, interval)
        pipeline.sent(pipeline.decide(t, position, velocity))

    sample(None)
    for _ in range(6000):
        physics.advance(pipeline.command, dt)
        t += dt
        sample(dt)
    before = observer.theta_hat
    physics.advance(pipeline.command, gap_s)
    t += gap_s
    sample(gap_s)
    right_after = observer.theta_hat
    for _ in range(200):
        physics.advance(pipeline.command, dt)
        t += dt
        sample(dt)
    return before, right_after, observer.theta_hat


def test_a_long_gap_between_samples_is_predicted_in_sub_steps_and_leaves_theta_hat_alone() -> None:
    before, right_after, later = _identified_then_gap(5.0, 0.05)
    assert np.array_equal(right_after, before)  # the sample that ends a gap adapts nothing
    assert np.linalg.norm(later - before) / np.linalg.norm(before) < 0.02
    # one step over the 5 s: psi theta_hat held at its midpoint value and one Euler step of adaptation
    before, right_after, _ = _identified_then_gap(5.0, None)
    assert np.linalg.norm(right_after - before) / np.linalg.norm(before) > 0.5


def test_the_excitation_measure_ages_over_a_gap_and_adds_nothing_for_it() -> None:
    from pieso_hil.core.identification import ExcitationMonitor

    psi = np.array([1.0, 2.0, 1.0])
    steady, gap = ExcitationMonitor((1.0, 1.0, 1.0), 10.0), ExcitationMonitor((1.0, 1.0, 1.0), 10.0)
    for monitor in (steady, gap):
        for _ in range(100):
            monitor.update(psi, 0.01)
    before = gap._information.copy()
    gap.update(psi, 5.0, adapted_s=0.0)
    assert np.allclose(gap._information, before * math.exp(-5.0 / 10.0))
    steady.update(psi, 5.0)
    assert np.trace(steady._information) > np.trace(gap._information)


def test_a_starting_estimate_outside_its_bounds_is_refused() -> None:
    """The projected step would put it on the bound at the first adapting step, a jump the paper's
    projection never makes (Corollary 2): refused at the start, naming the parameter (until
    2026-12-25 only the configs refused it; the API took it)."""
    settings = ObserverSettings(
        order=1,
        input_gain=1.0,
        bandwidth=5.0,
        gamma=(1.0, 1.0),
        lower=(-1.0, 0.0),
        upper=(1.0, 2.0),
        names=("a", "c"),
    )
    with pytest.raises(ValueError, match=r"^theta0: c = 3 is outside its bounds \[0, 2\]$"):
        PIESO(settings, lambda t, x, u: (u, 1.0), theta0=[0.5, 3.0])
    PIESO(settings, lambda t, x, u: (u, 1.0), theta0=[1.0, 0.0])  # on the bounds: inside
