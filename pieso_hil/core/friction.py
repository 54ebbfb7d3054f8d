"""Coulomb friction in the model, by name: smooth-sign regressors and their adaptation gate.

The drive model ``x2' = b u + d x2 + q`` gains friction terms written so that every friction
parameter is a positive level in rad/s^2 (the deceleration Coulomb friction causes):

    one level:      psi_f = -tanh(x2 / width)                         theta_f = f_c
    per direction:  psi_f = [-max(tanh(x2 / width), 0), -min(tanh(x2 / width), 0)]
                    theta_f = [f_pos, f_neg]

Near zero velocity the sign is ill-defined (the estimate x_hat2 is noise around 0): while
``|x_hat2| < deadband`` the adaptation of the friction directions is held (:class:`FrictionGate`).
Pure math: no config, no time, no files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["FrictionGate", "FrictionKind", "FrictionTerms", "breakaway_input", "friction_terms"]

FrictionKind = Literal["coulomb", "coulomb_per_direction"]


@dataclass(frozen=True)
class FrictionTerms:
    """The regressor formulas, parameter names and units the friction option adds."""

    formulas: tuple[str, ...]
    names: tuple[str, ...]
    units: tuple[str, ...]


def friction_terms(kind: FrictionKind, width: float) -> FrictionTerms:
    """The formulas (in :mod:`pieso_hil.core.formula` syntax) for ``kind`` at ``width`` rad/s."""
    if not width > 0:
        raise ValueError(f"friction width must be > 0 rad/s, got {width}")
    sign = f"tanh(x2/{width!r})"
    if kind == "coulomb":
        return FrictionTerms((f"-{sign}",), ("f_c",), ("rad/s^2",))
    if kind == "coulomb_per_direction":
        return FrictionTerms(
            (f"-max({sign}, 0)", f"-min({sign}, 0)"), ("f_pos", "f_neg"), ("rad/s^2", "rad/s^2")
        )
    raise ValueError(f"friction kind: 'coulomb' or 'coulomb_per_direction', got {kind!r}")


class FrictionGate:
    """Holds the adaptation of the friction directions while ``|x_hat2| < deadband`` rad/s.

    Called by the observer with the corrected state and the adaptation step ``tau`` (k entries),
    which it may change in place before ``theta_hat`` moves by it.
    """

    def __init__(self, indices: tuple[int, ...], deadband: float, velocity_index: int = 1) -> None:
        if deadband < 0:
            raise ValueError(f"friction deadband must be >= 0 rad/s, got {deadband}")
        self.indices = np.asarray(indices, dtype=int)
        self.deadband = float(deadband)
        self.velocity_index = velocity_index
        self.held_steps = 0  # adaptation steps the gate held (evidence of how often it acts)

    def __call__(self, z_hat: np.ndarray, tau: np.ndarray) -> None:
        if abs(z_hat[self.velocity_index]) < self.deadband:
            tau[self.indices] = 0.0
            self.held_steps += 1


def breakaway_input(levels: tuple[float, ...], b: float) -> tuple[float, ...]:
    """The input that just balances each friction level (``f / b``, the drive's input unit):
    the breakaway torque (Nm) of a torque-input drive, the breakaway voltage of a voltage one."""
    return tuple(level / b if b else float("nan") for level in levels)
