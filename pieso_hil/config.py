"""Pydantic models of the YAML configs; every error names its field and the allowed range."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)

from drivers.base import ACTIVATE_TIMEOUT_S
from drivers.protocols import PROTOCOLS, protocol
from pieso_hil.core.confidence import ConfidenceSettings
from pieso_hil.core.derived import DerivedQuantity
from pieso_hil.core.excitation import ExcitationSettings
from pieso_hil.core.formula import FormulaError, compile_of_names, compile_scalar, compile_vector
from pieso_hil.core.friction import FrictionTerms, friction_terms
from pieso_hil.core.identification import ConvergenceSettings
from pieso_hil.core.observer import ObserverSettings
from pieso_hil.drive_options import Cia402Config
from pieso_hil.errors import ConfigError, format_validation_error, load_yaml_mapping
from pieso_hil.runtime.clock import RealtimeSettings
from pieso_hil.runtime.safety import SafetySettings
from pieso_hil.sinks.rerun.config import RerunSinkConfig
from pieso_hil.sinks.zenoh.config import ZenohSinkConfig

__all__ = [
    "ObserverConfig",
    "PlantConfig",
    "ScenarioConfig",
    "SimulationConfig",
    "load_config",
]

Formula = str | float
Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class StrictModel(BaseModel):
    """Unknown keys, NaN and infinity are errors; models are immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _expand(
    value: float | list[float] | None, count: int, field: str, default: float
) -> list[float]:
    """A scalar means 'the same for every parameter'; a list must have one entry per parameter."""
    if value is None:
        return [default] * count
    if isinstance(value, (int, float)):
        return [float(value)] * count
    if len(value) != count:
        raise ValueError(
            f"{field} has {len(value)} entries but the regressor has {count} parameters: give one per parameter or a single number"
        )
    return [float(v) for v in value]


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


Model = TypeVar("Model", bound=BaseModel)


Settings = TypeVar("Settings")


def settings_of(model: BaseModel, settings: type[Settings], **extra: Any) -> Settings:
    """``settings`` (a dataclass of the runtime) from the validated fields of the same names.

    Lists become tuples (the runtime's settings are frozen); ``extra`` adds what the config does
    not hold. One copy by name, so a field added to both is carried without another line.
    """
    values = {}
    for item in dataclasses.fields(settings):  # type: ignore[arg-type]
        if item.name in extra:
            values[item.name] = extra[item.name]
        elif item.name in type(model).model_fields:
            value = getattr(model, item.name)
            values[item.name] = tuple(value) if isinstance(value, list) else value
    return settings(**values)


def load_config(path: str | Path, model: type[Model]) -> Model:
    """Read and validate a YAML config; every failure is one :class:`ConfigError` line."""
    data = load_yaml_mapping(path)
    try:
        return model.model_validate(data)
    except ValidationError as error:
        raise ConfigError(format_validation_error(error, model, str(path))) from None


# --- the service: pieso-hil run -------------------------------------------------------------


def _known_protocol(name: str) -> str:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r} (known: {', '.join(PROTOCOLS)})")
    return name


#: a protocol of :data:`drivers.protocols.PROTOCOLS`
ProtocolName = Annotated[str, AfterValidator(_known_protocol)]


class DriveConfig(StrictModel):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = Field(
        "pme1r-1", description="names results and key expressions"
    )
    protocol: ProtocolName = "pme1r"
    # the drive's identity as the fleet registry keeps it (docs/registry.md): drives of one model
    # are compared with each other, one serial's runs make its history
    model: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.+-]{1,64}$")] | None = Field(
        None, description="the drive's model (e.g. PME1R); the registry compares drives by it"
    )
    serial: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:+-]{1,64}$")] | None = Field(
        None, description="the drive's serial number, where the protocol does not report one"
    )
    node_id: Annotated[int, Field(ge=0)] = Field(
        1, description="0 up to the protocol's highest node id"
    )
    input_limit: Positive = Field(
        10.0, description="largest |command| the drive accepts, V (pme1r) or Nm (odrive)"
    )
    sample_period_s: Annotated[float, Field(gt=0, le=1.0, allow_inf_nan=False)] = Field(
        0.01, description="the drive's feedback period"
    )
    activate_timeout_s: Annotated[float, Field(gt=0, le=60.0, allow_inf_nan=False)] = Field(
        ACTIVATE_TIMEOUT_S, description="wait this long for the drive to report enabled"
    )
    # ODrive only (drivers/odrive.py): the frame layout, and what Set_Limits is computed from
    firmware: Literal["auto", "0.6", "0.5"] = Field(
        "auto", description="ODrive firmware; auto: asked at configure"
    )
    torque_constant: Positive | None = Field(
        None, description="ODrive: motor Nm/A (8.27 / KV); sets its current limit"
    )
    vel_gain: Positive = Field(
        1.0 / 6.0, description="ODrive: controller.config.vel_gain, Nm/(turn/s)"
    )
    cia402: Cia402Config = Field(
        default_factory=Cia402Config, description="CiA 402 only: mode, PDOs, units"
    )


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


class RunObserverConfig(ObserverConfig):
    """The PIESO for a drive (paper, Section 5): ``x2' = b u + d x2 + q``, Table 5's gains by default.

    The service's default law is the normalised gradient (robust to the signals' size); the
    paper's law stays selectable with ``adaptation: gradient``.
    """

    order: Annotated[int, Field(ge=1, le=6)] = 2
    bandwidth: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False)] = 5.0
    gamma: NonNegative | list[NonNegative] = [15.0, 1.0, 0.5]
    regressor: list[Formula] | None = ["u", "x2", "1"]
    parameter_names: list[str] | None = ["b", "d", "q"]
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
        description="auto: s of samples after which the delay with the smallest residual is kept",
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


class ExcitationConfig(StrictModel):
    kind: Literal["steps", "prbs", "multisine", "none"] = "steps"
    amplitude: Annotated[float, Field(ge=0, allow_inf_nan=False)] = Field(
        0.5, description="|u| <= amplitude, the drive's input unit"
    )
    min_level_fraction: Annotated[float, Field(ge=0, le=1)] = 0.3
    dwell_s: tuple[Positive, Positive] = (0.5, 2.0)
    frequencies_hz: list[Positive] = [0.1, 0.23, 0.47, 0.9, 1.7]
    ramp_in_s: NonNegative = 1.0
    seed: int = 1
    position_window: tuple[Finite, Finite] | None = Field(
        (-50.0, 50.0), description="rad: the guard turns the signal back before it"
    )
    guard_lookahead_s: NonNegative = 0.5
    guard_level_fraction: Annotated[float, Field(gt=0, le=1)] = 0.6
    # several drives (``drives:``): each its own seed (the top level's + its index) at once, or one
    # axis at a time for round_robin_s each, the others held at zero (coupled joints)
    schedule: Literal["independent", "round_robin"] = "independent"
    round_robin_s: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)] = Field(
        10.0, description="s each axis is excited in turn (schedule: round_robin)"
    )

    @model_validator(mode="after")
    def _ranges(self) -> ExcitationConfig:
        if self.dwell_s[0] > self.dwell_s[1]:
            raise ValueError(
                f"excitation.dwell_s must be [low, high] with low <= high, got {list(self.dwell_s)}"
            )
        if (
            self.position_window is not None
            and not self.position_window[0] < self.position_window[1]
        ):
            raise ValueError(
                f"excitation.position_window must be [low, high] with low < high, got {list(self.position_window)}"
            )
        return self

    def settings(self) -> ExcitationSettings:
        return settings_of(self, ExcitationSettings)


class RealtimeConfig(StrictModel):
    fifo_priority: Annotated[int, Field(ge=1, le=99)] | None = None
    cpu_affinity: list[Annotated[int, Field(ge=0)]] | None = None
    lock_memory: bool = False
    freeze_gc: bool = False

    def settings(self) -> RealtimeSettings:
        return settings_of(self, RealtimeSettings)


class LoopConfig(StrictModel):
    rate_hz: Annotated[float, Field(ge=1, le=1000, allow_inf_nan=False)] = 100.0
    max_catch_up: Annotated[int, Field(ge=0, le=100)] = Field(
        5, description="periods behind after which missed ticks are skipped"
    )
    realtime: RealtimeConfig = RealtimeConfig()


class SafetyConfig(StrictModel):
    max_command: Positive = Field(
        2.0, description="hard bound on |command|, the drive's input unit"
    )
    feedback_timeout_ticks: Annotated[int, Field(ge=1, le=1000)] = Field(
        3, description="ticks without new feedback: zero, deactivate, fault"
    )
    position_window: tuple[Finite, Finite] | None = Field(
        (-80.0, 80.0), description="rad at the motor shaft: leaving it is a fault"
    )
    max_velocity: Positive | None = Field(100.0, description="rad/s: above it is a fault")
    max_send_failures: Annotated[int, Field(ge=1, le=1000)] = 3
    #: several drives: a fault on one stops every axis (stop_all) or only that one (stop_axis)
    on_axis_fault: Literal["stop_all", "stop_axis"] = "stop_all"
    first_feedback_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0

    def settings(self, loop_period_s: float) -> SafetySettings:
        return settings_of(self, SafetySettings, loop_period_s=loop_period_s)


class ModelCheckConfig(StrictModel):
    """The model check (pieso_hil/core/model_check.py): the residual tested for missing terms.

    Off by default: on the exact emulator it still raises a false "model mismatch" in 2 of 12
    seeded runs and finds 5 % friction in 1 of 12 (docs/real-drives.md); a verdict that cries wolf
    is not one a user can act on. ``enabled: true`` reports it, as an experiment.
    """

    enabled: bool = False
    window_s: Annotated[float, Field(ge=5, le=600, allow_inf_nan=False)] = Field(
        60.0, description="s of recent samples tested"
    )
    min_share: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.01, description="share of the residual a term must explain"
    )
    min_effect: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.015, description="a term's RMS as a fraction of the model's acceleration RMS"
    )
    alpha: Annotated[float, Field(gt=0, lt=0.5)] = Field(
        1e-3, description="significance of the F test"
    )
    resonance_min_share: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.2, description="share of the residual's power in one spectral peak"
    )
    resonance_min_effect: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.1, description="the peak's RMS as a fraction of the model's acceleration RMS"
    )


class DerivedQuantityConfig(StrictModel):
    """A physical quantity from the parameters: ``J: {formula: 1/b, unit: kg m^2}``."""

    formula: str = Field(description="a formula of the parameter names (pieso_hil/core/formula.py)")
    unit: str = ""


class IdentificationConfig(StrictModel):
    pe_window_s: Positive = Field(10.0, description="window of the excitation measure, s")
    settle_window_s: Positive = Field(
        20.0, description="s, the window the confidence intervals are fitted over"
    )
    tolerance: Annotated[float, Field(gt=0, le=1)] = Field(
        0.05, description="converged: ||half-widths|| <= tolerance ||theta_hat||"
    )
    min_time_constants: Positive = Field(
        2.0, description="excitation: the window must span this many slowest time constants"
    )
    stop_when_converged: bool = False
    validation_window_s: Positive = 20.0
    model_check: ModelCheckConfig = ModelCheckConfig()
    #: named quantities from the parameters, each with its interval (pieso_hil/core/derived.py)
    derived: dict[str, DerivedQuantityConfig] = {}
    confidence_low_band: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.25,
        description="the model-error term's second fit, at this fraction of observer.bandwidth; 0: off",
    )
    # the intervals (pieso_hil.core.confidence): over settle_window_s, verdict at `tolerance`
    confidence_level: Annotated[float, Field(ge=0.5, le=0.999)] = Field(
        0.95, description="two-sided level of every interval"
    )
    confidence_block_s: Annotated[float, Field(ge=0.1, le=10)] = Field(
        2.0, description="s, batch-means block: >> 1 / observer.bandwidth, <= settle_window_s / 4"
    )

    @model_validator(mode="after")
    def _blocks(self) -> IdentificationConfig:
        if self.settle_window_s < 4 * self.confidence_block_s:
            raise ValueError(
                "identification.confidence_block_s: at most settle_window_s / 4 ="
                f" {self.settle_window_s / 4:g} s, got {self.confidence_block_s:g} s"
            )
        return self

    def convergence_settings(self) -> ConvergenceSettings:
        return settings_of(self, ConvergenceSettings)

    def confidence_settings(self) -> ConfidenceSettings:
        """The intervals' settings: the window and tolerance are the verdict's own."""
        return ConfidenceSettings(
            level=self.confidence_level,
            window_s=self.settle_window_s,
            block_s=self.confidence_block_s,
            tolerance=self.tolerance,
            low_band=self.confidence_low_band,
        )


class ResultsConfig(StrictModel):
    dir: str = "runs"
    periodic_s: Annotated[float, Field(gt=0, le=3600)] = Field(
        1.0, description="results rewritten this often during a run"
    )
    record_can: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+\.(log|asc|blf|csv)$")] | None = (
        Field(
            "can.log",
            description="the run's CAN traffic, by python-can's logger: .log (candump), .asc, .blf or .csv; null: off",
        )
    )
    record_trajectory: bool = Field(
        True, description="trajectory.csv: the estimates after every tick, at full precision"
    )


class SinksConfig(StrictModel):
    status_line: Literal["auto", "on", "off"] = "auto"
    zenoh: ZenohSinkConfig | None = Field(None, description="publish over Zenoh (README, 'Zenoh')")
    rerun: RerunSinkConfig | None = Field(
        None, description="the live Rerun dashboard (README, 'Rerun')"
    )


class ControlConfig(StrictModel):
    """Remote control over Zenoh queryables: off unless enabled."""

    enabled: bool = False
    start_paused: bool = Field(
        False, description="hold the excitation at zero until a remote 'start'"
    )


class EmulatorRef(StrictModel):
    """Start the PME1R emulator in-process on the run's (virtual) bus."""

    config: str | None = Field(None, description="emulator YAML; default: its built-in defaults")
    seed: int | None = None
    plant: dict[str, float] | None = Field(
        None, description="plant fields that replace the YAML's (one joint of a rig, say)"
    )
    faults: dict[str, Any] | None = Field(None, description="fault fields that replace the YAML's")


class AxisConfig(StrictModel):
    """One drive of a several-drive run: what differs from the run's top level, merged onto it
    section by section (a key given here replaces the top level's; the rest is inherited)."""

    drive: dict[str, Any] = Field(description="the DriveConfig fields that differ; name required")
    bus: dict[str, Any] | None = Field(None, description="its own bus; default: the top level's")
    emulator: dict[str, Any] | None = None
    observer: dict[str, Any] | None = None
    excitation: dict[str, Any] | None = None
    safety: dict[str, Any] | None = None
    identification: dict[str, Any] | None = None


#: the sections a drive of ``drives:`` may give: AxisConfig's
AXIS_SECTIONS = ("drive", "bus", "emulator", "observer", "excitation", "safety", "identification")


class RunConfig(StrictModel):
    """``pieso-hil run``: a drive on CAN, identified live (or several, ``drives:``)."""

    duration_s: Annotated[float, Field(gt=0, le=1e6)] | None = 60.0
    drive: DriveConfig = DriveConfig()
    bus: dict[str, Any] = Field(
        description="python-can arguments: interface, channel, bitrate, ..."
    )
    observer: RunObserverConfig = RunObserverConfig()
    excitation: ExcitationConfig = ExcitationConfig()
    loop: LoopConfig = LoopConfig()
    safety: SafetyConfig = SafetyConfig()
    identification: IdentificationConfig = IdentificationConfig()
    results: ResultsConfig = ResultsConfig()
    sinks: SinksConfig = SinksConfig()
    control: ControlConfig = ControlConfig()
    emulator: EmulatorRef | None = None
    #: several drives in one run, each inheriting the top level (docs/several-drives.md)
    drives: Annotated[list[AxisConfig], Field(min_length=1, max_length=64)] | None = None
    _axes: list[RunConfig] = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _several(self) -> RunConfig:
        """Each of ``drives`` as a one-drive config, validated as one; names and nodes unique."""
        if self.drives is None:
            return self
        top = self.model_dump(mode="json", exclude={"drives"})
        axes: list[RunConfig] = []
        for index, entry in enumerate(self.drives):
            document = {key: value for key, value in top.items()}
            for section in AXIS_SECTIONS:
                given = getattr(entry, section)
                if given is None:
                    continue
                inherited = document.get(section)
                document[section] = (
                    {**inherited, **given} if isinstance(inherited, dict) else dict(given)
                )
            if "seed" not in (entry.excitation or {}):  # independent excitations by default
                document["excitation"] = {
                    **document["excitation"],
                    "seed": self.excitation.seed + index,
                }
            if "name" not in entry.drive:
                raise ValueError(f"drives[{index}].drive.name: required (names results and keys)")
            try:
                axes.append(RunConfig.model_validate(document))
            except ValidationError as error:
                raise ValueError(
                    f"drives[{index}] ({entry.drive['name']}): "
                    + format_validation_error(error, RunConfig, "").removeprefix(": ")
                ) from None
        names = [axis.drive.name for axis in axes]
        if len(set(names)) != len(names):
            raise ValueError(f"drives: the drive names must differ, got {names}")
        nodes = [
            (json.dumps(axis.bus, sort_keys=True), axis.drive.protocol, axis.drive.node_id)
            for axis in axes
        ]
        for index, node in enumerate(nodes):
            if node in nodes[:index]:
                raise ValueError(
                    f"drives[{index}] ({names[index]}): {node[1]} node {node[2]} is already"
                    f" drives[{nodes.index(node)}] on the same bus"
                )
        cia402 = [i for i, axis in enumerate(axes) if axis.drive.protocol == "cia402"]
        for index in cia402:
            first = next(i for i in cia402 if nodes[i][0] == nodes[index][0])
            if first != index:
                raise ValueError(
                    f"drives[{index}] ({names[index]}): one CiA 402 drive per bus (each produces"
                    f" its bus's SYNC); drives[{first}] is on this bus already"
                )
        # drives of different protocols on one bus must not share a frame id
        ids = [protocol(axis.drive.protocol).frame_ids(axis.drive.node_id) for axis in axes]
        for index in range(len(axes)):
            for other in range(index):
                shared = ids[index] & ids[other]
                if nodes[index][0] == nodes[other][0] and shared:
                    raise ValueError(
                        f"drives[{index}] ({names[index]}): its frame id 0x{min(shared)[0]:03x} is"
                        f" also drives[{other}]'s ({names[other]}) on the same bus"
                    )
        problem = self.rerun_problem()
        if problem:
            raise ValueError(problem)
        self._axes = axes
        return self

    def rerun_problem(self) -> str:
        """Why ``sinks.rerun`` cannot serve this run ("" if it can): --rerun comes after loading."""
        rerun = self.sinks.rerun
        if self.drives is not None and rerun is not None and rerun.live:
            return (
                "sinks.rerun: with drives: only save is built (each drive's run.rrd in its folder,"
                " one recording id: `rerun RUN/*/run.rrd` shows them together); serve, spawn and"
                " connect show one drive"
            )
        return ""

    def axes(self) -> list[RunConfig]:
        """One config per drive: ``drives:`` expanded, or this config itself."""
        return list(self._axes) if self.drives is not None else [self]

    @model_validator(mode="after")
    def _limits(self) -> RunConfig:
        if not isinstance(self.bus.get("interface"), str) or not self.bus["interface"]:
            raise ValueError(
                "bus.interface: required, the python-can interface name (socketcan, virtual, remote, ...)"
            )
        drive_class = protocol(self.drive.protocol)
        limit, unit = drive_class.INPUT_RANGE, drive_class.INPUT_UNIT
        if self.drive.node_id > drive_class.HIGHEST_NODE_ID:
            raise ValueError(
                f"drive.node_id: {self.drive.protocol} node ids are 0..{drive_class.HIGHEST_NODE_ID}, "
                f"got {self.drive.node_id}"
            )
        if self.drive.input_limit > limit:
            raise ValueError(
                f"drive.input_limit: {self.drive.input_limit:g} {unit} exceeds the {self.drive.protocol} drive's range of {limit:g} {unit}"
            )
        if self.safety.max_command > self.drive.input_limit:
            raise ValueError(
                f"safety.max_command: {self.safety.max_command:g} {unit} exceeds drive.input_limit {self.drive.input_limit:g} {unit}"
            )
        if self.excitation.amplitude > self.safety.max_command:
            raise ValueError(
                f"excitation.amplitude: {self.excitation.amplitude:g} {unit} exceeds safety.max_command {self.safety.max_command:g} {unit}"
            )
        guard, window = self.excitation.position_window, self.safety.position_window
        if (
            guard is not None
            and window is not None
            and not (window[0] < guard[0] and guard[1] < window[1])
        ):
            raise ValueError(
                f"excitation.position_window {list(guard)} must lie inside safety.position_window {list(window)} rad"
            )
        if self.drive.protocol == "odrive":
            from drivers.odrive import limits_problem  # the drive's limits come from this config

            problem = limits_problem(self.drive.torque_constant, self.safety.max_velocity)
            if problem:
                raise ValueError(problem)
        try:
            self.derived_quantities()  # the formulas compile against the model's parameter names
        except FormulaError as error:
            raise ValueError(str(error)) from None
        if self.emulator is not None and self.bus.get("interface") != "virtual":
            raise ValueError(
                "emulator: the in-process emulator needs bus.interface 'virtual' (run pieso-sim for other buses)"
            )
        if self.emulator is not None and (
            self.emulator.config or self.emulator.plant or self.emulator.faults
        ):
            from sim.config import emulator_config_with

            ref = self.emulator
            try:  # the emulator's own validation, before any bus opens
                emulator_config_with(
                    ref.config, self.bus, {}, {"plant": ref.plant, "faults": ref.faults}
                )
            except ConfigError as error:
                raise ValueError(f"emulator.config: {error}") from None
        return self

    @property
    def input_unit(self) -> str:
        return protocol(self.drive.protocol).INPUT_UNIT

    def derived_quantities(self) -> list[DerivedQuantity]:
        """``identification.derived``, compiled against the model's parameter names."""
        names = self.observer.run_settings().parameter_names
        return [
            DerivedQuantity(
                name,
                spec.unit,
                spec.formula,
                compile_of_names(spec.formula, names, f"identification.derived.{name}.formula"),
            )
            for name, spec in self.identification.derived.items()
        ]

    @property
    def parameter_units(self) -> list[str]:
        if self.observer.parameter_units is not None:
            return list(self.observer.parameter_units)
        friction = (
            list(self.observer.friction.terms().units) if self.observer.friction is not None else []
        )
        if self.observer.regressor == ["u", "x2", "1"]:
            return [
                f"rad/s^2/{self.input_unit}",
                "1/s",
                "rad/s^2",
                *friction,
            ]  # b, d, q of x2' = b u + d x2 + q
        return [""] * len(self.observer.regressor or []) + friction
