"""``observer`` of a run: the scenario's observer with the drive model's regressor and friction."""

from __future__ import annotations

from dataclasses import replace
from typing import Annotated, Literal

from pydantic import (
    Field,
    model_validator,
)

from pieso_hil.config.base import Finite, Formula, NonNegative, Positive, StrictModel
from pieso_hil.config.scenario import ObserverConfig
from pieso_hil.core.formula import FormulaError, compile_vector
from pieso_hil.core.friction import FrictionTerms, friction_terms
from pieso_hil.core.observer import ObserverSettings


class FrictionConfig(StrictModel):
    """Coulomb friction in the drive model (pieso_hil/core/friction.py): positive levels, rad/s^2."""

    kind: Literal["coulomb", "coulomb_per_direction"] = Field(
        "coulomb", description="one level, or one per direction"
    )
    width: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] = Field(
        0.05, description="rad/s: tanh(x2/width)"
    )
    deadband: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)] = Field(
        0.1, description="rad/s: friction adaptation held while |x_hat2| is below it"
    )
    gamma: NonNegative = Field(1.0, description="adaptation gain of each friction level")
    bound: Positive = Field(1000.0, description="rad/s^2: 0 <= level <= bound")

    def terms(self) -> FrictionTerms:
        return friction_terms(self.kind, self.width)


#: the demo drive model's regressor: b u + d x2 + q
_DEFAULT_REGRESSOR: list[Formula] = ["u", "x2", "1"]


class RunObserverConfig(ObserverConfig):
    """The PIESO for a drive (paper, Section 5): ``x2' = b u + d x2 + q``, Table 5's gains by default.

    The service's default law is the normalised gradient (robust to the signals' size); the
    paper's law stays selectable with ``adaptation: gradient``.
    """

    order: Annotated[int, Field(ge=1, le=6)] = 2
    bandwidth: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)] = 5.0
    gamma: NonNegative | list[NonNegative] = Field(default_factory=lambda: [15.0, 1.0, 0.5])
    regressor: list[Formula] | None = Field(default_factory=lambda: _DEFAULT_REGRESSOR.copy())
    parameter_names: list[str] | None = Field(default_factory=lambda: ["b", "d", "q"])
    parameter_units: list[str] | None = None
    input_gain: Finite | None = 0.0
    theta_bound: Positive | list[Positive] | None = 1000.0
    adaptation: Literal["gradient", "normalized"] = "normalized"
    max_adaptation_rate: Positive = 2.0
    normalization_floor: Positive = 0.1
    max_interval_s: Positive | None = (
        0.05  # 5 samples at 100 Hz: longer only after lost samples or in a log's gap
    )
    input_delay_ticks: Annotated[int, Field(ge=0, le=50)] | Literal["auto"] = Field(
        0,
        description="ticks a sample reaches the host late beyond its own (transport delay): it is paired with the command sent that many ticks earlier",
    )
    input_delay_max_ticks: Annotated[int, Field(ge=1, le=20)] = Field(
        5, description="auto: delays 0..this are searched"
    )
    input_delay_decide_s: Annotated[float, Field(gt=1, le=600, allow_inf_nan=False)] = Field(
        20.0,
        description="auto: s of samples at the first check; then every quarter of it until one delay's residual is clearly the smallest (pieso_hil.core.delay.MIN_CONTRAST)",
    )
    friction: FrictionConfig | None = Field(
        None, description="add Coulomb friction terms to the regressor (docs/real-drives.md)"
    )

    @model_validator(mode="after")
    def _shapes(self) -> RunObserverConfig:
        try:
            compile_vector(self.regressor or [], self.order, "observer.regressor")
            settings = self.run_settings()
            self.check_initial(settings)
        except FormulaError as error:
            raise ValueError(str(error)) from None
        if (
            self.parameter_units is not None
            and len(self.parameter_units) != settings.parameter_count
        ):
            raise ValueError(
                f"observer.parameter_units has {len(self.parameter_units)} entries, the regressor has {settings.parameter_count} parameters"
            )
        return self

    def run_settings(self) -> ObserverSettings:
        settings = self.settings(
            self.order, self.regressor or [], 0.0 if self.input_gain is None else self.input_gain
        )
        return settings if self.friction is None else with_friction(settings, self.friction)

    def model_regressor(self) -> list[Formula]:
        """The regressor the observer runs: ``regressor`` and the friction terms."""
        extra = list(self.friction.terms().formulas) if self.friction is not None else []
        return [*(self.regressor or []), *extra]


def with_friction(settings: ObserverSettings, friction: FrictionConfig) -> ObserverSettings:
    """``settings`` with the friction parameters appended (gain, bounds [0, bound], names)."""
    terms = friction.terms()
    count = len(terms.names)
    names = (*settings.parameter_names, *terms.names) if settings.names else ()
    return replace(
        settings,
        gamma=(*settings.gamma, *[friction.gamma] * count),
        lower=(*settings.lower, *[0.0] * count),
        upper=(*settings.upper, *[friction.bound] * count),
        names=names,
    )
