"""The model's sections of ``identified.yaml``: its friction terms by name, and the model check.

Runs from the results writer (a worker thread, about once a second) and at the end of a run:
never on the loop's hot path.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pieso_hil.config import RunConfig, settings_of
from pieso_hil.core.friction import breakaway_input
from pieso_hil.core.model_check import ModelCheckSettings, check_identification
from pieso_hil.core.pipeline import Identification

__all__ = [
    "MODEL_CHECK_REUSE_S",
    "combined_verdict",
    "delay_ticks",
    "friction_section",
    "friction_truth",
    "model_check_section",
    "summary_lines",
]


def friction_section(config: RunConfig, theta: np.ndarray) -> dict[str, Any] | None:
    """The friction levels, their width and deadband, and the breakaway input they imply."""
    friction = config.observer.friction
    if friction is None:
        return None
    names = list(config.observer.run_settings().parameter_names)
    terms = friction.terms()
    levels = tuple(float(theta[names.index(name)]) for name in terms.names)
    b = float(theta[names.index("b")]) if "b" in names else float("nan")
    unit = config.input_unit
    breakaway = breakaway_input(levels, b)
    derived_name = "breakaway_torque" if unit == "Nm" else "breakaway_input"
    section: dict[str, Any] = {
        "kind": friction.kind,
        "model": " ".join(
            f"- {name} {formula.lstrip('-')}" for name, formula in zip(terms.names, terms.formulas)
        ),
        "width_rad_s": friction.width,
        "deadband_rad_s": friction.deadband,
        "levels_rad_s2": dict(zip(terms.names, levels)),
        derived_name: {
            "unit": unit,
            **{name: value for name, value in zip(terms.names, breakaway)},
        },
    }
    if friction.kind == "coulomb":
        # moving, -F+ forward and +F- back are -(F+ + F-)/2 sign(v) - (F+ - F-)/2: the constant
        # term takes the second part, and the data tell the two apart only at rest
        section["one_level"] = (
            "where the two directions' friction differs, the level is their mean and the constant"
            " term includes half their difference (docs/real-drives.md, section 2)"
        )
    return section


def delay_ticks(config: RunConfig, ident: Identification) -> int | None:
    """The input delay the samples are paired with: configured, or found (None while searching)."""
    if ident.delay_search is not None:
        return ident.delay_search.found
    return int(config.observer.input_delay_ticks)


def friction_truth(config: RunConfig, emulator_config: Any) -> tuple[float, ...]:
    """The emulated drive's friction levels (rad/s^2) in the model's order; () without friction terms."""
    friction = config.observer.friction
    if friction is None:
        return ()
    positive, negative = emulator_config.nonideal.friction_level(
        emulator_config.plant.total_inertia
    )
    return (positive,) if friction.kind == "coulomb" else (positive, negative)


def summary_lines(identified: dict[str, Any]) -> list[str]:
    """What the CLI adds to its summary: friction's breakaway input, and a model check that failed."""
    lines = []
    friction = identified.get("friction")
    if friction is not None:
        key = "breakaway_torque" if "breakaway_torque" in friction else "breakaway_input"
        entry = friction[key]
        values = ", ".join(
            f"{name} {value:.4g} {entry['unit']}" for name, value in entry.items() if name != "unit"
        )
        lines.append(f"  {key.replace('_', ' ')}: {values}")
    check = identified.get("model_check")
    if check is not None and check["verdict"] == "model mismatch":
        span = check.get("span_s", check["window_s"])  # older documents: the window
        lines.append(f"  model check: model mismatch over the last {span:.3g} s")
        for finding in check["findings"]:
            at = f" at {finding['frequency_hz']:.2f} Hz" if "frequency_hz" in finding else ""
            lines.append(
                f"    {finding['term']}{at} ({finding['meaning']}) explains {finding['share_percent']:.1f} % of the residual;"
                f" add: {finding['add']}"
            )
    return lines


def model_check_settings(config: RunConfig) -> ModelCheckSettings:
    """``identification.model_check``'s thresholds as the check's settings (the rest its defaults)."""
    return settings_of(config.identification.model_check, ModelCheckSettings)


#: s of observer time over which a provisional document (the periodic files, a query while the
#: run goes on) reuses its drive's last model check: the check judges a window of 60 s by default,
#: and at 16 drives, checked every second, it was most of the results writer's time, which the
#: loop's ticks waited for; the final documents are always checked afresh
MODEL_CHECK_REUSE_S = 10.0


def model_check_section(
    config: RunConfig, ident: Identification, regressor: Any
) -> dict[str, Any] | None:
    """The model check over the recent window (``None`` when ``identification.model_check`` is off);
    ``checked_at_s``: the observer time it was made at."""
    cfg = config.identification.model_check
    if not cfg.enabled:
        return None
    delay = config.observer.input_delay_ticks
    check = check_identification(
        ident,
        regressor,
        config.observer.model_regressor(),
        config.drive.sample_period_s,
        model_check_settings(config),
        # a delay the search measured is its evidence's; a configured one is tested
        input_delay_ticks=delay if isinstance(delay, int) else None,
    )
    return check.as_dict() | {
        "window_s": cfg.window_s,
        # s the check's samples span: less than the window while the run is younger than it
        "span_s": min(cfg.window_s, check.samples * config.drive.sample_period_s),
        "checked_at_s": ident.observer.t,
    }


def combined_verdict(convergence_verdict: str, model_check: dict[str, Any] | None) -> str:
    """'model mismatch' when the model check found a missing term, else the convergence verdict."""
    if model_check is not None and model_check.get("verdict") == "model mismatch":
        return "model mismatch"
    return convergence_verdict
