"""The confidence intervals: the regression they rest on, their calibration, their verdict."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from bench.confidence import LINKS, BatchPhysics, coverage
from pieso_hil.config import DerivedQuantityConfig, RunConfig, load_config
from pieso_hil.core.confidence import Confidence, ConfidenceSettings, describe_direction
from pieso_hil.core.filtered_regression import FilteredRegression, measured_interval_row
from pieso_hil.errors import ConfigError
from pieso_hil.offline.emulated import identify_offline
from sim.config import load_emulator_config
from sim.pme1r import PME1RPhysics

DEMO = "configs/pme1r_demo.yaml"


def _regression(
    theta: np.ndarray,
    noise: float,
    seconds: float,
    seed: int,
    bandwidth: float = 10.0,
    settings: ConfidenceSettings | None = None,
) -> Confidence:
    """delta_hat as the ESO sees it for a fixed theta_hat = 0: F(psi theta) plus white noise."""
    rng = np.random.default_rng(seed)
    dt = 0.01
    steps = int(seconds / dt)
    settings = settings if settings is not None else ConfidenceSettings(window_s=20.0)
    confidence = Confidence(settings, 3, bandwidth, len(theta))
    # the same filter F(s) = bandwidth^3 / (s + bandwidth)^3, integrated on its own
    probe = FilteredRegression(3, bandwidth, len(theta), 20.0, 2.0, 0.25)
    level = 0.0
    for j in range(steps):
        if j % 73 == 0:
            level = rng.choice([-1.0, 1.0])
        psi = np.array([level, np.sin(0.7 * j * dt), 1.0])[: len(theta)]
        probe.add(psi, theta, 0.0, dt, True)
        filtered = float(probe._state[2, len(theta)])  # F(psi theta)
        confidence.update(j * dt, psi, np.zeros(len(theta)), filtered + noise * rng.normal(), dt)
    return confidence


def test_a_noiseless_regression_fits_theta_exactly() -> None:
    theta = np.array([25.3, -1.54, -0.5])
    fit = _regression(theta, 0.0, 30.0, seed=1).intervals
    assert fit is not None and fit.blocks == 10  # 20 s of 2 s blocks
    assert fit.theta_ls == pytest.approx(theta, rel=1e-6, abs=1e-8)
    assert np.all(fit.standard_error < 1e-6)


def test_with_the_low_band_fit_as_the_estimate_the_intervals_are_built_around_it() -> None:
    """``estimate: low_band_fit``: the centre is the low band's fit (not theta_hat, 0 here), the
    spread that fit's own standard error plus the share of the model error its band leaves."""
    theta = np.array([25.3, -1.54, -0.5])
    settings = ConfidenceSettings(window_s=20.0, estimate="low_band_fit")
    fit = _regression(theta, 0.5, 30.0, seed=3, settings=settings).intervals
    observer = _regression(theta, 0.5, 30.0, seed=3).intervals
    assert fit is not None and observer is not None
    assert fit.estimate == "low_band_fit" and observer.estimate == "observer"
    assert fit.theta_low is not None and np.array_equal(fit.value, fit.theta_low)
    assert np.array_equal(observer.value, np.zeros(3))  # theta_hat
    assert np.array_equal(fit.theta_low, observer.theta_low)  # the same evidence, two readings
    assert fit.model_bias is not None and observer.model_error is not None
    assert fit.model_bias == pytest.approx(0.25 * observer.model_error)
    assert fit.half_width == pytest.approx(fit.half_width_at(fit.value), rel=1e-12)
    assert fit.half_width == pytest.approx(
        fit.quantile * fit.standard_error + fit.model_bias + fit.resolution, rel=1e-12
    )
    assert not np.allclose(fit.standard_error, observer.standard_error)  # the low fit's own
    assert np.all(np.abs(fit.value - theta) <= fit.half_width)


def test_the_low_band_fit_as_the_estimate_needs_a_low_band(tmp_path) -> None:
    document = yaml.safe_load(Path(DEMO).read_text())
    document["identification"] |= {"estimate": "low_band_fit", "confidence_low_band": 0}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(document))
    with pytest.raises(ConfigError, match=re.escape("identification.estimate: low_band_fit needs")):
        load_config(path, RunConfig)


def test_the_evidence_regressor_is_the_interval_s_measured_mean_motion() -> None:
    """The regression's row over an interval: psi at its midpoint, of the two measured positions'
    mean and the mean velocity between them, the input held over it; higher states the
    observer's."""
    calls = []

    def regressor(t: float, x: np.ndarray, u: float) -> list[float]:
        calls.append((t, list(x), u))
        return [u, x[1], -np.tanh(x[1] / 0.05), x[2]]

    row = measured_interval_row(regressor, 2.0, 0.01, np.array([9.0, 9.0, 7.0]), 1.0, 1.02, 0.3)
    ((t, x, u),) = calls
    assert t == pytest.approx(2.005) and u == 0.3
    assert x == pytest.approx([1.01, 2.0, 7.0])
    assert row == pytest.approx([0.3, 2.0, -np.tanh(40.0), 7.0])


def test_the_interval_of_white_noise_covers_at_its_level() -> None:
    theta = np.array([2.0, -1.0, 0.5])
    held = np.zeros(3)
    runs = 24
    for seed in range(runs):
        fit = _regression(theta, 0.5, 22.0, seed=seed).intervals
        assert fit is not None
        held += np.abs(fit.theta_ls - theta) <= fit.quantile * fit.standard_error
    assert np.all(held / runs >= 0.85), held / runs
    assert np.any(held < runs)  # an interval that always holds would be too wide to mean anything


def test_describe_direction_names_the_combination() -> None:
    assert describe_direction(np.array([0.0, 1.0, 0.0]), ["b", "d", "q"]) == "d"
    assert describe_direction(np.array([-0.9, 0.01, 0.45]), ["b", "d", "q"]) == "b - 0.5 q"


def test_the_block_must_fit_four_times_in_the_window(tmp_path) -> None:
    original = Path(DEMO).read_text()
    text = original.replace(
        "stop_when_converged: false", "stop_when_converged: false\n  confidence_block_s: 6"
    )
    path = tmp_path / "run.yaml"
    path.write_text(text)
    with pytest.raises(
        ConfigError,
        match=re.escape(
            "identification.confidence_block_s: at most settle_window_s / 4 = 5 s, got 6 s"
        ),
    ):
        load_config(path, RunConfig)


def test_the_batch_physics_is_the_emulators() -> None:
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update={"velocity_noise": 0.0}
    )
    batch, single = BatchPhysics(params, 2, seed=0), PME1RPhysics(params)
    commands = np.random.default_rng(3).uniform(-2.0, 2.0, 200)
    for u in commands:
        batch.advance(np.array([u, u]), 0.01)
        single.advance(float(u), 0.01)
        position, velocity = batch.measure()
        assert (position[0], velocity[1]) == pytest.approx(single.measure(), rel=1e-12, abs=1e-12)


@pytest.mark.slow  # a seed sweep (12 to 17 s on 2 cores): `make test-slow`, as the others
def test_in_class_coverage_over_20_seeds() -> None:
    """Stiff link (inside the model class), quantised encoder, the demo's excitation: >= 85 %."""
    table = coverage("stiff", seeds=20, seconds=40.0, first_seed=100)
    assert table["fitted"] == 20
    assert all(share >= 0.85 for share in table["coverage"].values()), table


def test_the_demo_ends_with_intervals_around_the_truth_and_converged() -> None:
    """The demo's config on the in-class plant: converged in 60 s, the truth in every interval."""
    config = load_config(DEMO, RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )
    result = identify_offline(config, params, 60.0, seed=1)
    assert result.verdict == "converged"
    fit = result.intervals
    assert fit is not None
    half_width = fit.half_width_at(result.theta_hat[-1])
    assert np.all(np.abs(result.theta_hat[-1] - result.theta_true) <= half_width)
    assert np.linalg.norm(half_width) <= 0.05 * np.linalg.norm(result.theta_hat[-1])


@pytest.mark.slow  # a seed sweep: `make test-slow`, as the others
def test_flexible_link_coverage_over_20_seeds_from_the_model_error_term() -> None:
    """The demo's flexible link (outside the model class): the band term keeps coverage >= 85 %."""
    table = coverage("flexible", seeds=20, seconds=40.0, first_seed=100)
    assert table["fitted"] == 20
    assert all(share >= 0.85 for share in table["coverage"].values()), table


def _without_latency_term(config: RunConfig) -> RunConfig:
    """``config`` with no command latency allowed for (offline, the physics has none)."""
    identification = config.identification.model_copy(update={"unseen_latency_s": 0.0})
    return config.model_copy(update={"identification": identification})


def test_the_demo_plant_ends_converged_with_the_truth_inside_because_of_the_model_error() -> None:
    """The demo's own emulator (4 Hz link): every interval holds the rigid truth, converged; without
    the model-error term the interval of b does not (the window's fit is 2 % low). The latency term,
    about a tenth of b's half-width here, is off: offline there is no latency to allow for."""
    config = _without_latency_term(load_config(DEMO, RunConfig))
    params = load_emulator_config("configs/emulator/pme1r_demo.yaml").plant
    result = identify_offline(config, params, 60.0, seed=1)
    fit = result.intervals
    assert fit is not None and fit.model_error is not None
    value = result.theta_hat[-1]
    half_width = fit.half_width_at(value)
    assert result.verdict == "converged"
    assert np.all(np.abs(value - result.theta_true) <= half_width), (value, half_width)
    without = half_width - fit.model_error
    assert abs(value[0] - result.theta_true[0]) > without[0]  # the term is what covers b
    assert fit.latency is None


@pytest.mark.parametrize("seed", [1, 2])
def test_a_command_latency_the_host_cannot_see_biases_the_fit_by_the_latency_term(
    seed: int,
) -> None:
    """Stiff link (in the model class), each command reaching the physics 0.3 ms after its sample:
    not told it, the window's fit of b and d moves outside the interval without the latency term
    (0.05 % and 0.06 %, against the 0.02 % of everything else); the term, the bias of a 1 ms
    latency predicted from the window's own moments, covers it, and scaled to 0.3 ms it is the
    shift the latency gave, to 2 %."""
    config = load_config(DEMO, RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )
    unseen = identify_offline(config, params, 60.0, seed=seed, command_latency_s=3e-4)
    told = identify_offline(
        config, params, 60.0, seed=seed, command_latency_s=3e-4, latency_seen=True
    )
    fit, told_fit = unseen.intervals, told.intervals
    assert fit is not None and fit.latency is not None and told_fit is not None
    value = unseen.theta_hat[-1]
    half_width = fit.half_width_at(value)
    miss = np.abs(value - unseen.theta_true)
    assert unseen.verdict == "converged" and np.all(miss <= half_width), (value, half_width)
    # the window's fit is the latency's bias away from the truth: outside its own sampling spread
    # and resolution (and the model error, about none here), inside with the latency term
    assert fit.resolution is not None and fit.model_error is not None
    own = fit.quantile * fit.standard_error + fit.resolution + fit.model_error
    fit_miss = np.abs(fit.theta_ls - unseen.theta_true)
    assert np.all(fit_miss[:2] > own[:2]) and np.all(fit_miss <= own + fit.latency), (
        fit_miss,
        own,
        fit.latency,
    )
    shift = np.abs(fit.theta_ls - told_fit.theta_ls)
    assert shift == pytest.approx(fit.latency * 0.3, rel=0.02)
    assert config.identification.unseen_latency_s == 1e-3


def test_lost_samples_leave_a_command_latency_s_effect_on_the_fit_as_it_is_without_them() -> None:
    """The same 0.3 ms command latency, told the host or not, with a fifth of the samples lost
    (each lost tick sends its command again, its next sample ends two periods): the fit moves by
    what it moves without the losses, and by the latency term. Before 2026-12-25 a command sent
    again took the command's place, so the told run lost that interval's latency blend: q's move
    with the losses was 8 % off its move without them (now 1 %; at 90 s 0.073 against 0.040 %)."""
    config = load_config(DEMO, RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )

    def shift(loss: float) -> tuple[np.ndarray, np.ndarray]:
        """The fit's move by the latency, and the latency term scaled to it (of the truth)."""
        runs = [
            identify_offline(
                config,
                params,
                60.0,
                seed=1,
                command_latency_s=3e-4,
                latency_seen=told,
                sample_loss=loss,
            )
            for told in (False, True)
        ]
        unseen, told_run = (run.intervals for run in runs)
        assert unseen is not None and told_run is not None and unseen.latency is not None
        scale = np.abs(runs[0].theta_true)
        return (unseen.theta_ls - told_run.theta_ls) / scale, unseen.latency * 0.3 / scale

    without, _ = shift(0.0)
    lossy, term = shift(0.2)
    assert lossy == pytest.approx(without, rel=0.03)
    assert np.abs(lossy) == pytest.approx(term, rel=0.02)


def _applied_at_sample_run(latency_s: float, seed: int) -> tuple[Any, np.ndarray]:
    """60 s of the stiff link as an ODrive-like drive reports it: each sample carries the input in
    force as it was taken (the command, which reached the physics ``latency_s`` after the sample
    before it); the host sees no latency. The window's fit and the rigid truth."""
    from pieso_hil.runtime.wiring import build_pipeline
    from sim.nonideal import NonIdealConfig, make_physics

    config = load_config(DEMO, RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )
    pipeline = build_pipeline(config)
    pipeline.applied_at_sample = True  # as build_pipeline gives an ODrive config's
    physics = make_physics(params, NonIdealConfig(), seed=seed)
    dt = config.drive.sample_period_s
    position, velocity = physics.measure()
    command, before = pipeline.on_sample(0.0, position, velocity, None), 0.0
    for j in range(6000):
        if latency_s > 0:
            physics.advance(before, latency_s)
        physics.advance(command, dt - latency_s)
        before = command
        position, velocity = physics.measure()
        now = (j + 1) * dt
        pipeline.observe(now, position, velocity, dt, applied=command)
        command = pipeline.decide(now, position, velocity)
        pipeline.sent(command)
    confidence = pipeline.identification.confidence
    assert confidence is not None
    return confidence.intervals, np.asarray(physics.rigid_parameters())


def test_an_input_the_drive_reports_at_its_sample_gets_the_latency_term_too() -> None:
    """A drive's applied input taken as it sampled (ODrive's Torque_Target) leaves the interval
    holding the one before until the command arrived: its step is the applied value before less
    the one now (before 2026-12-25 none, and no latency term: b and d then missed their intervals
    at 1 ms). At 0.5 ms the fit moves by half the term, and the truth stays inside."""
    exact, truth = _applied_at_sample_run(0.0, seed=1)
    late, _ = _applied_at_sample_run(5e-4, seed=1)
    assert exact is not None and late is not None and late.latency is not None
    assert np.abs(late.theta_ls - exact.theta_ls) == pytest.approx(0.5 * late.latency, rel=0.05)
    assert late.resolution is not None and late.model_error is not None
    own = late.quantile * late.standard_error + late.resolution + late.model_error
    miss = np.abs(late.theta_ls - truth)
    assert np.all(miss <= own + late.latency) and np.any(miss[:2] > own[:2]), (miss, own)


@pytest.mark.parametrize(
    ("name", "at_sample"),
    [("odrive_can0.yaml", True), ("pme1r_demo.yaml", False), ("cia402_demo.yaml", False)],
)
def test_whether_an_applied_input_is_the_sample_s_is_the_driver_s_to_say(
    name: str, at_sample: bool
) -> None:
    """ODrive's Torque_Target is the value as it sampled; CiA 402's target is SYNC-latched, held
    over the whole cycle; PME1R reports none."""
    from pieso_hil.runtime.wiring import build_pipeline

    config = load_config(f"configs/{name}", RunConfig)
    assert build_pipeline(config).applied_at_sample is at_sample


def test_the_latency_term_is_the_input_step_s_moments_through_the_fit() -> None:
    """A regression whose data carry an input step's effect ``g tau s`` beside ``F(psi) theta``: the
    fit moves by the term's ``g tau H^-1 sum F psi^T F s dt``, and the term is that at its latency."""
    rng = np.random.default_rng(4)
    dt, theta, gain, tau = 0.01, np.array([25.3, -1.54, -0.5]), 30.0, 2e-3
    settings = ConfidenceSettings(window_s=20.0, unseen_latency_s=tau)
    exact, shifted = (Confidence(settings, 3, 10.0, 3, input_gain=lambda: gain) for _ in "ab")
    probe = FilteredRegression(3, 10.0, 3, 20.0, 2.0, 0.25)
    level, before = 0.0, 0.0
    for j in range(3000):
        if j % 73 == 0:
            level = float(rng.choice([-1.0, 1.0]))
        step = before - level
        before = level
        psi = np.array([level, np.sin(0.7 * j * dt), 1.0])
        # F(psi theta) and F(s) with s the step per second: the latency's extra acceleration
        probe.add(psi, theta, 0.0, dt, True, None, step)
        filtered, filtered_step = float(probe._state[2, 3]), float(probe._state[2, 4])
        noise = 1e-3 * rng.normal()
        exact.update(j * dt, psi, np.zeros(3), filtered + noise, dt, True, None, step)
        shifted.update(
            j * dt,
            psi,
            np.zeros(3),
            filtered + gain * tau * filtered_step + noise,
            dt,
            True,
            None,
            step,
        )
    fit, moved = exact.intervals, shifted.intervals
    assert fit is not None and moved is not None and fit.latency is not None
    assert np.abs(moved.theta_ls - fit.theta_ls) == pytest.approx(fit.latency, rel=1e-6)
    assert np.all(fit.latency > 1e-4 * np.abs(theta))  # a real shift, not a rounding


def test_the_model_error_term_is_about_zero_inside_the_model_class() -> None:
    """Stiff link: the low band's fit agrees with the window's within noise and the fit's own
    resolution, so the term does not widen an in-class interval (seed 2: 5e-4 on b, 2e-5 of it,
    against 5.5e-4 of sampling and 5e-3 of resolution; since the regression filters by the
    observer's own filter its sampling part is a tenth of what it was)."""
    config = load_config(DEMO, RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )
    result = identify_offline(config, params, 40.0, seed=2)
    fit = result.intervals
    assert fit is not None and fit.model_error is not None and fit.resolution is not None
    without = fit.quantile * fit.standard_error + fit.resolution
    assert np.all(fit.model_error <= 0.25 * without + 1e-12), fit


def test_derived_quantities_carry_the_parameters_intervals_by_the_delta_method() -> None:
    """J = 1/b: value 1/b, half-width h_b / b^2 to first order (b_ls differs from b by ~0.1 %)."""
    from pieso_hil.core.derived import derived_entries

    config = load_config(DEMO, RunConfig)
    derived = {
        "J": DerivedQuantityConfig(formula="1/b", unit="V s^2/rad"),
        "tau": DerivedQuantityConfig(formula="-1/d", unit="s"),
        "speed_per_volt": DerivedQuantityConfig(formula="-b/d", unit="rad/s/V"),
    }
    identification = config.identification.model_copy(update={"derived": derived})
    config = config.model_copy(update={"identification": identification})
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS["stiff"]
    )
    result = identify_offline(config, params, 40.0, seed=3)
    fit = result.intervals
    assert fit is not None
    theta = result.theta_hat[-1]
    entries = derived_entries(config.derived_quantities(), theta, fit)
    b, h_b = theta[0], fit.half_width_at(theta)[0]
    assert entries["J"]["value"] == pytest.approx(1.0 / b)
    assert entries["J"]["half_width"] == pytest.approx(h_b / b**2, rel=1e-2)
    assert entries["tau"]["value"] == pytest.approx(-1.0 / theta[1])
    assert entries["J"]["interval"][0] < 1.0 / result.theta_true[0] < entries["J"]["interval"][1]
    # one latency moves b and d together: -b/d's share is the gradient along that one vector,
    # a quarter of the sum of its parts here (the parts' sum was used until 2026-12-25)
    b_ls, d_ls = fit.theta_ls[0], fit.theta_ls[1]
    d = theta[1]
    gradient = np.array([-1.0 / d, b / d**2, 0.0])
    assert fit.latency_bias is not None and fit.model_error is not None
    assert fit.resolution is not None
    along = abs(float(gradient @ fit.latency_bias))
    expected = (
        fit.quantile * float(np.sqrt(gradient @ fit.covariance @ gradient))
        + abs(-b / d + b_ls / d_ls)
        + float(np.abs(gradient) @ (fit.model_error + fit.resolution))
        + along
    )
    assert entries["speed_per_volt"]["half_width"] == pytest.approx(expected, rel=1e-4)
    assert along < 0.5 * float(np.abs(gradient) @ np.abs(fit.latency_bias))


def test_a_derived_formula_with_an_unknown_name_is_one_line_naming_the_field(tmp_path) -> None:
    document = yaml.safe_load(Path(DEMO).read_text())
    document["identification"]["derived"] = {"J": {"formula": "1/bb", "unit": "kg m^2"}}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(document))
    with pytest.raises(
        ConfigError, match=r"identification\.derived\.J\.formula: unknown name 'bb'"
    ):
        load_config(path, RunConfig)
