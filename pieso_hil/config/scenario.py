"""The offline scenario (``pieso-hil simulate``): the observer, the plant, the simulation."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import (
    Field,
    model_validator,
)

from pieso_hil.config.base import Finite, Formula, NonNegative, Positive, StrictModel, _expand
from pieso_hil.core.formula import FormulaError, compile_scalar, compile_vector
from pieso_hil.core.observer import ObserverSettings


class ObserverConfig(StrictModel):
    """The PIESO's tuning. Defaults follow the paper; sizes follow the regressor."""

    bandwidth: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)] = Field(
        description="observer bandwidth omega_o, rad/s: every pole at -bandwidth"
    )
    gamma: NonNegative | list[NonNegative] = Field(
        0.0, description="adaptation gains, diag(Gamma); 0 = plain ESO"
    )
    regressor: list[Formula] | None = Field(
        None, description="psi(t, x_hat, u); default: the plant's"
    )
    parameter_names: list[str] | None = None
    input_gain: Finite | None = Field(None, description="known input gain b; default: the plant's")
    theta_bound: Positive | list[Positive] | None = Field(
        None,
        description="projection bound theta_M (Remark 2): -theta_M <= theta_hat <= theta_M; none = unbounded",
    )
    theta_lower: list[Finite] | None = Field(
        None, description="per-parameter lower bounds (instead of theta_bound)"
    )
    theta_upper: list[Finite] | None = Field(
        None, description="per-parameter upper bounds (instead of theta_bound)"
    )
    theta0: list[Finite] | None = None
    z0: list[Finite] | None = None
    hold_off_s: NonNegative = Field(
        0.0, description="adaptation held off for this long after start (peaking)"
    )
    adaptation: Literal["gradient", "normalized"] = "gradient"
    max_adaptation_rate: Positive = Field(
        1.0, description="normalized law: the adaptation's rate along the regressor, 1/s"
    )
    normalization_floor: Positive = Field(
        0.1, description="normalized law: floor of the normaliser psi Gamma psi^T, 1/s"
    )
    max_interval_s: Positive | None = Field(
        None,
        description="s: longer sample intervals are predicted in sub-steps, adaptation waits 5/bandwidth after them; none = one step",
    )

    def settings(
        self,
        order: int,
        default_regressor: list[Formula],
        default_input_gain: float,
        field: str = "observer",
    ) -> ObserverSettings:
        """The observer's settings for a plant of ``order``; raises ``ValueError`` naming the field."""
        k = len(self.regressor or default_regressor)
        gamma = _expand(self.gamma, k, f"{field}.gamma", 0.0)
        bound = _expand(self.theta_bound, k, f"{field}.theta_bound", math.inf)
        lower = self.theta_lower if self.theta_lower is not None else [-b for b in bound]
        upper = self.theta_upper if self.theta_upper is not None else bound
        for name, values in ((f"{field}.theta_lower", lower), (f"{field}.theta_upper", upper)):
            if len(values) != k:
                raise ValueError(
                    f"{name} has {len(values)} entries, the regressor has {k} parameters"
                )
        for i, (lo, hi) in enumerate(zip(lower, upper)):
            if not lo < hi:
                raise ValueError(
                    f"{field}: bounds of parameter {i + 1} are empty (lower {lo} must be below upper {hi})"
                )
        names = tuple(self.parameter_names or ())
        if names and len(names) != k:
            raise ValueError(
                f"{field}.parameter_names has {len(names)} entries, the regressor has {k} parameters"
            )
        return ObserverSettings(
            order=order,
            input_gain=default_input_gain if self.input_gain is None else self.input_gain,
            bandwidth=self.bandwidth,
            gamma=tuple(gamma),
            lower=tuple(float(v) for v in lower),
            upper=tuple(float(v) for v in upper),
            hold_off_s=self.hold_off_s,
            law=self.adaptation,
            max_rate=self.max_adaptation_rate,
            normalization_floor=self.normalization_floor,
            names=names,
            max_interval_s=math.inf if self.max_interval_s is None else self.max_interval_s,
        )

    def check_initial(self, settings: ObserverSettings, field: str = "observer") -> None:
        k, m = settings.parameter_count, settings.extended_order
        if self.theta0 is not None:
            if len(self.theta0) != k:
                raise ValueError(
                    f"{field}.theta0 has {len(self.theta0)} entries, the regressor has {k} parameters"
                )
            for i, (value, lo, hi) in enumerate(zip(self.theta0, settings.lower, settings.upper)):
                if not lo <= value <= hi:
                    raise ValueError(
                        f"{field}.theta0[{i}] = {value} lies outside its bounds [{lo}, {hi}]"
                    )
        if self.z0 is not None and len(self.z0) != m:
            raise ValueError(
                f"{field}.z0 has {len(self.z0)} entries, the extended state has m = n + 1 = {m}"
            )


class PlantConfig(StrictModel):
    """The simulated plant (paper, eq. 6): ``x' = A_n x + b_n (b u + psi(t, x, u) theta)``."""

    order: Annotated[int, Field(ge=1, le=12)] = Field(description="n, the plant's order")
    input_gain: Finite = Field(1.0, description="b, the known input gain")
    input: Formula = Field(
        0.0, description="u(t), held over each sample interval (zero-order hold)"
    )
    regressor: list[Formula] = Field(min_length=1, description="psi(t, x, u) of the true plant")
    theta: list[Finite] = Field(min_length=1, description="the true parameters")
    parameter_names: list[str] | None = None
    x0: list[Finite] | None = None


class SimulationConfig(StrictModel):
    duration_s: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)]
    rate_hz: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)] = Field(
        100.0, description="observer rate"
    )
    plant_step_s: Annotated[float, Field(gt=0, le=0.1, allow_inf_nan=False)] = Field(
        0.002, description="longest integration substep of the plant between samples"
    )
    record_hz: Annotated[float, Field(gt=0, allow_inf_nan=False)] = Field(
        10.0, description="rate of the trajectory in the result"
    )


class ScenarioConfig(StrictModel):
    """A simulated identification run: ``pieso-hil simulate``."""

    name: str = "scenario"
    description: str = ""
    plant: PlantConfig
    observer: ObserverConfig
    simulation: SimulationConfig

    @model_validator(mode="after")
    def _consistent(self) -> ScenarioConfig:
        plant, observer = self.plant, self.observer
        n = plant.order
        if len(plant.theta) != len(plant.regressor):
            raise ValueError(
                f"plant.theta has {len(plant.theta)} entries but plant.regressor has {len(plant.regressor)}: one parameter per regressor entry"
            )
        if plant.x0 is not None and len(plant.x0) != n:
            raise ValueError(f"plant.x0 has {len(plant.x0)} entries, plant.order is {n}")
        if plant.parameter_names is not None and len(plant.parameter_names) != len(plant.theta):
            raise ValueError(
                f"plant.parameter_names has {len(plant.parameter_names)} entries, plant.theta has {len(plant.theta)}"
            )
        if observer.regressor is not None and len(observer.regressor) != len(plant.theta):
            raise ValueError(
                f"observer.regressor has {len(observer.regressor)} entries but plant.theta has {len(plant.theta)}: "
                "identification compares them one to one"
            )
        try:
            compile_vector(plant.regressor, n, "plant.regressor")
            compile_scalar(plant.input, 0, "plant.input")
            compile_vector(observer.regressor or plant.regressor, n, "observer.regressor")
            settings = observer.settings(n, plant.regressor, plant.input_gain)
            observer.check_initial(settings)
        except FormulaError as error:
            raise ValueError(str(error)) from None
        return self

    def observer_settings(self) -> ObserverSettings:
        names = self.observer.parameter_names or self.plant.parameter_names
        settings = self.observer.settings(
            self.plant.order, self.plant.regressor, self.plant.input_gain
        )
        if names and not settings.names:
            settings = ObserverSettings(**{**settings.__dict__, "names": tuple(names)})
        return settings
