"""Formulas from config: whitelisted, compiled once, never eval'd as text."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pieso_hil.core.formula import (
    FormulaError,
    compile_array_vector,
    compile_scalar,
    compile_vector,
    used_names,
)


def test_paper_regressors_and_inputs_evaluate() -> None:
    psi = compile_vector(
        ["sin(t)**2", "cos(3*t)", "1", "x2", "u", "2*sin(t) + 2*sin(3*t)"], 2, "psi"
    )
    t, x, u = 0.7, (0.1, -2.5), 1.5
    assert psi(t, x, u) == pytest.approx(
        (math.sin(t) ** 2, math.cos(3 * t), 1.0, -2.5, 1.5, 2 * math.sin(t) + 2 * math.sin(3 * t))
    )
    assert compile_scalar("sin(t)", 0, "input")(1.0, ()) == pytest.approx(math.sin(1.0))
    assert compile_scalar(3, 0, "input")(1.0, ()) == 3.0


def test_functions_constants_and_names() -> None:
    f = compile_scalar("clip(x1, -1, 1) + sign(-2) + max(1, 2, 3) + pi - e", 1, "f")
    assert f(0.0, (5.0,)) == pytest.approx(1 - 1 + 3 + math.pi - math.e)
    assert used_names(["u", "x2 * sin(t)"], 2, "psi") == {"u", "x2", "t"}


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("y", "unknown name 'y'"),
        ("x3", "unknown name 'x3'"),
        ("sin(t", "bad syntax"),
        ("__import__('os').system('true')", "unknown function '__import__('os').system'"),
        ("__import__('os')", "unknown function '__import__'"),
        ("().__class__", "'Attribute' is not allowed"),
        ("[1, 2]", "'List' is not allowed"),
        ("lambda: 1", "'Lambda' is not allowed"),
        ("'text'", "only numbers"),
        ("True", "only numbers"),
        ("sin(t, t)", "takes 1 argument"),
        ("sin(x=t)", "no keyword"),
        ("sin", "is a function"),
        ("t if t else 1", "'IfExp' is not allowed"),
        ("", "empty formula"),
        ("x1 < x2", "'Compare' is not allowed"),
    ],
)
def test_bad_formulas_name_the_field(text: str, reason: str) -> None:
    with pytest.raises(FormulaError) as error:
        compile_vector(["u", text], 2, "observer.regressor")
    assert str(error.value).startswith("observer.regressor[1]: ")
    assert reason in str(error.value)


def test_integer_power_towers_are_not_folded_at_compile_time() -> None:
    f = compile_scalar("9**9**9", 0, "f")  # constants become floats: no giant integer is built
    assert math.isnan(f(0.0, ()))  # the float power overflows: undefined, as arrays say


@pytest.mark.parametrize(
    "text", ["sqrt(x2)", "x2**0.5", "log(x2)", "1/(x2 + 1)", "sign(x2 * 0.0 / 0.0 + x1)"]
)
def test_a_term_python_cannot_evaluate_is_nan_as_the_array_version_says(text: str) -> None:
    """Where Python raises or goes complex (``sqrt(-1)``, ``(-1)**0.5``, ``log(-1)``, ``1/0``) the
    term is NaN, as numpy's is, so a single observer and the bank both report themselves diverged
    (until 2026-12-25 the single one raised TypeError or ValueError: a traceback)."""
    scalar = compile_vector(["u", text], 2, "observer.regressor")
    array = compile_array_vector(["u", text], 2, "observer.regressor")
    x = [0.5, -1.0]
    with np.errstate(all="ignore"):
        expected = array(np.array([0.0]), np.array([x]), np.array([0.3]))[0]
    got = scalar(0.0, x, 0.3)
    assert math.isnan(got[1]), got  # (the row is undefined: the other terms may be NaN too)
    assert not np.isfinite(expected[1]), expected


@given(st.text(max_size=60))
def test_any_text_compiles_or_raises_formula_error(text: str) -> None:
    try:
        compile_vector([text], 2, "psi")
    except FormulaError:
        pass
