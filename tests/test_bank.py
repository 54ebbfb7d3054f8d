"""The observer bank: every axis equal to its own single PIESO, and the array formulas to the scalar."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pieso_hil.core.bank import BankDiverged, BankMember, ObserverBank
from pieso_hil.core.formula import FUNCTIONS, compile_array_vector, compile_vector
from pieso_hil.core.observer import PIESO, ObserverSettings

TERMS = ["u", "x2", "sign(x2)", "sin(t)**2", "1"]
AXES = 8
INTERVALS = np.array([0.0085, 0.0095, 0.01, 0.0103, 0.0117])  # s


def _settings(rng: np.random.Generator, law: str, axis: int) -> ObserverSettings:
    k = len(TERMS)
    return ObserverSettings(
        order=2,
        input_gain=float(rng.uniform(0.5, 30.0)),
        bandwidth=float(rng.uniform(10.0, 80.0)),
        gamma=tuple(float(g) for g in rng.uniform(0.0, 5.0, k)),
        lower=tuple(float(v) for v in rng.uniform(-20.0, -1.0, k)),
        upper=tuple(float(v) for v in rng.uniform(1.0, 20.0, k)),
        hold_off_s=float(rng.uniform(0.0, 3.0)),
        law=law,  # type: ignore[arg-type]
        max_rate=float(rng.uniform(0.5, 3.0)),
        normalization_floor=float(rng.uniform(0.05, 1.0)),
        # axis 0 without a limit: its 0.35 s gap is one step, as the single observer takes it
        max_interval_s=math.inf if axis == 0 else float(rng.uniform(0.02, 0.05)),
    )


@pytest.mark.parametrize("law", ["gradient", "normalized"])
def test_every_axis_equals_its_single_observer_over_60_s(law: str) -> None:
    rng = np.random.default_rng(20)
    settings = [_settings(rng, law, axis) for axis in range(AXES)]
    z0 = rng.uniform(-1.0, 1.0, (AXES, 3))
    theta0 = rng.uniform(-1.0, 1.0, (AXES, len(TERMS)))
    t0 = rng.uniform(0.0, 1.0, AXES)
    scalar = compile_vector(TERMS, 2, "psi")
    singles = [PIESO(s, scalar, z0[i], theta0[i], float(t0[i])) for i, s in enumerate(settings)]
    bank = ObserverBank(settings, compile_array_vector(TERMS, 2, "psi"), z0, theta0, t0)
    amplitude, frequency = rng.uniform(0.2, 2.0, AXES), rng.uniform(0.3, 3.0, AXES)
    u = np.zeros(AXES)
    t = t0.copy()
    steps = 6000  # 60 s at 100 Hz
    worst = {"z": 0.0, "theta": 0.0}
    adapted = np.zeros(AXES, dtype=bool)
    for j in range(steps):
        # measured intervals jitter; from a few values, so that both sides' model caches serve
        dt = rng.choice(INTERVALS, AXES)
        if j == 2000:
            dt[[0, 3, 5]] = 0.35  # lost samples: 35 periods on three axes
        if j % 50 == 0:
            u = rng.uniform(-1.0, 1.0, AXES)  # the input the drive holds
        if j == 3000:
            bank.freeze(2)
            singles[2].freeze()
        if j == 4000:
            bank.resume(2)
            singles[2].resume()
        t += dt
        y = amplitude * np.sin(frequency * t) + 0.01 * rng.standard_normal(AXES)
        bank.step(y, u, dt)
        for i, single in enumerate(singles):
            single.step(float(y[i]), float(u[i]), float(dt[i]))
        z_single = np.array([s.z_hat for s in singles])
        theta_single = np.array([s.theta_hat for s in singles])
        worst["z"] = max(
            worst["z"], float(np.max(np.abs(bank.z_hat - z_single) / (1.0 + np.abs(z_single))))
        )
        worst["theta"] = max(
            worst["theta"],
            float(np.max(np.abs(bank.theta_hat - theta_single) / (1.0 + np.abs(theta_single)))),
        )
        assert np.array_equal(bank.adapting, [s.adapting for s in singles]), f"step {j}"
        adapted |= bank.adapting
    assert worst["z"] <= 1e-12 and worst["theta"] <= 1e-12, worst
    assert np.array_equal(bank.t, [s.t for s in singles])
    assert list(bank.steps) == [s.steps for s in singles] == [steps] * AXES
    assert list(bank.gaps) == [s.gaps for s in singles] == [0, 0, 0, 1, 0, 1, 0, 0]
    np.testing.assert_allclose(
        bank.regressor_row, [s.regressor_row for s in singles], rtol=1e-12, atol=1e-12
    )
    # the run exercised what it compares: adaptation on every axis, theta_hat moved off theta0
    assert adapted.all()
    assert np.all(np.abs(bank.theta_hat - theta0).max(axis=1) > 1e-3)


def test_array_formulas_equal_the_scalar_ones() -> None:
    rng = np.random.default_rng(7)
    texts = [
        "sin(t)**2 + cos(3*t) - tan(x1/9)",
        "asin(clip(x1, -1, 1)) + acos(clip(x2/4, -1, 1)) + atan(u) + atan2(x2, x1)",
        "sinh(x1/3) * cosh(u) - tanh(x2)",
        "exp(-abs(x1)) + log(1 + abs(x2)) + log10(2 + u) + sqrt(abs(x1) + 1)",
        "sign(x2) + floor(x1) + ceil(u) + hypot(x1, x2)",
        "min(x1, x2, u) + max(x1, 0.5) + clip(x2, -0.5, 0.5)",
        "x1 % 0.7 - 2 ** x2 + pi * e",
        "1",
        "sign(x1 - x1)",
    ]
    used = {name for name in FUNCTIONS if any(f"{name}(" in text for text in texts)}
    assert used == set(FUNCTIONS), set(FUNCTIONS) - used
    scalar = compile_vector(texts, 2, "psi")
    array = compile_array_vector(texts, 2, "psi")
    points = 500
    t = rng.uniform(-10.0, 10.0, points)
    x = rng.uniform(-3.0, 3.0, (points, 2))
    u = rng.uniform(-1.0, 1.0, points)
    rows = array(t, x, u)
    assert rows.shape == (points, len(texts))
    expected = np.array([scalar(float(t[i]), x[i], float(u[i])) for i in range(points)])
    np.testing.assert_allclose(rows, expected, rtol=1e-14, atol=1e-14)


def test_shapes_that_differ_are_refused() -> None:
    base = dict(order=2, input_gain=1.0, bandwidth=20.0, gamma=(1.0,), lower=(-1.0,), upper=(1.0,))
    regressor = compile_array_vector(["1"], 2, "psi")
    with pytest.raises(ValueError, match="axis 1: every observer of a bank needs order 2"):
        ObserverBank(
            [ObserverSettings(**base), ObserverSettings(**{**base, "order": 3})], regressor
        )  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="law 'gradient'"):
        ObserverBank(
            [ObserverSettings(**base), ObserverSettings(**{**base, "law": "normalized"})], regressor
        )  # type: ignore[arg-type]
    bank = ObserverBank([ObserverSettings(**base)] * 2, regressor)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dt > 0"):
        bank.step(np.zeros(2), np.zeros(2), np.array([0.01, 0.0]))
    assert list(bank.steps) == [0, 0]
    # a starting estimate outside its bounds, as PIESO refuses it (projection.check_start)
    with pytest.raises(ValueError, match=r"^theta0: axis 1's theta1 = 3 is outside its bounds"):
        bank.reset(theta0=[[0.0], [3.0]])


def test_a_diverging_axis_keeps_its_state_and_the_others_step() -> None:
    base = dict(order=1, input_gain=1.0, bandwidth=20.0, gamma=(0.0,), lower=(-1.0,), upper=(1.0,))
    # axis 1's sample overflows its correction
    bank = ObserverBank([ObserverSettings(**base)] * 3, compile_array_vector(["x1"], 1, "psi"))  # type: ignore[arg-type]
    with np.errstate(all="ignore"), pytest.raises(BankDiverged) as raised:
        bank.step(np.array([0.1, 1e308, 0.1]), np.zeros(3), np.full(3, 0.01))
    assert raised.value.axes == (1,)
    assert list(bank.steps) == [1, 0, 1]
    assert bank.z_hat[1].tolist() == [0.0, 0.0]
    assert np.all(np.isfinite(bank.z_hat)) and bank.z_hat[0, 0] > 0.0


def test_axes_that_take_no_sample_in_a_step_are_left_exactly_as_they_were() -> None:
    """``where``: a loop's axes do not all have a new sample each round (a lost frame, a late
    tick's second sample); those that do equal their single observers, the others do not move."""
    rng = np.random.default_rng(21)
    settings = [_settings(rng, "normalized", axis) for axis in range(AXES)]
    z0 = rng.uniform(-1.0, 1.0, (AXES, 3))
    theta0 = rng.uniform(-1.0, 1.0, (AXES, len(TERMS)))
    scalar = compile_vector(TERMS, 2, "psi")
    singles = [PIESO(s, scalar, z0[i], theta0[i]) for i, s in enumerate(settings)]
    bank = ObserverBank(settings, compile_array_vector(TERMS, 2, "psi"), z0, theta0)
    member = BankMember(bank, 7, scalar)  # axis 7 steps alone through its member
    t = np.zeros(AXES)
    u = np.zeros(AXES)
    idle_rounds = 0
    for j in range(3000):
        where = rng.random(AXES) < 0.7
        where[7] = False
        where[0] = j != 1500 and where[0]  # at least one axis idle in some rounds ...
        if j % 40 == 0:
            u = rng.uniform(-1.0, 1.0, AXES)
        dt = rng.choice(INTERVALS, AXES)
        if j == 1200:
            dt[[2, 4]] = 0.3  # a gap on an axis that steps (if it does) ...
            where[4] = False  # ... and on one that does not: not read
        t[where] += dt[where]
        y = np.where(where, np.sin(1.3 * t), np.nan)  # an idle axis's entries are not read
        before = bank.z_hat, bank.theta_hat, bank.t.copy(), bank.steps.copy()
        bank.step(y, np.where(where, u, np.inf), np.where(where, dt, -1.0), where)
        idle = ~where
        idle_rounds += int(idle[:7].any())
        assert np.array_equal(bank.z_hat[idle], before[0][idle]), f"round {j}"
        assert np.array_equal(bank.theta_hat[idle], before[1][idle])
        assert np.array_equal(bank.t[idle], before[2][idle])
        assert np.array_equal(bank.steps[idle], before[3][idle])
        for i in np.flatnonzero(where):
            singles[i].step(float(y[i]), float(u[i]), float(dt[i]))
        if j % 3 == 0:
            t[7] += dt[7]
            y7 = math.sin(1.3 * t[7])
            member.step(y7, float(u[7]), float(dt[7]))
            singles[7].step(y7, float(u[7]), float(dt[7]))
    z_single = np.array([s.z_hat for s in singles])
    theta_single = np.array([s.theta_hat for s in singles])
    np.testing.assert_allclose(bank.z_hat, z_single, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bank.theta_hat, theta_single, rtol=1e-12, atol=1e-12)
    assert list(bank.steps) == [s.steps for s in singles]
    assert list(bank.gaps) == [s.gaps for s in singles]
    # a member stepping alone is PIESO.step on the bank's row: its single observer, bit for bit
    assert member.steps == 1000 and member.t == singles[7].t
    assert np.array_equal(member.z_hat, singles[7].z_hat)
    assert np.array_equal(member.theta_hat, singles[7].theta_hat)
    assert member.adapting == singles[7].adapting and member.adapting
    assert idle_rounds > 2000 and bank.gaps[4] == 0  # what the test is about happened
