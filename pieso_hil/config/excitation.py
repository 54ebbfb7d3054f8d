"""The excitation section: the signal, its position guard, and how ``amplitude: auto`` searches."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from pieso_hil.config.base import Finite, NonNegative, Positive, StrictModel, settings_of
from pieso_hil.core.excitation import ExcitationSettings

__all__ = ["AUTO_START_FRACTION", "AUTO_TARGET_MARGIN", "AutoAmplitudeConfig", "ExcitationConfig"]

# excitation.amplitude: auto, by default: the first amplitude as a share of safety.max_command,
# and the target rate as a multiple of what the convergence verdict needs
AUTO_START_FRACTION = 0.05
AUTO_TARGET_MARGIN = 1.5


class AutoAmplitudeConfig(StrictModel):
    """``excitation.amplitude: auto`` (pieso_hil/core/amplitude.py): how the amplitude is found."""

    start: Positive | None = Field(
        None,
        description="the first amplitude, the drive's input unit (null: 5 % of safety.max_command)",
    )
    target_rate_per_s: Positive | None = Field(
        None,
        description="1/s, the excitation rate to reach (null: 1.5 identification.min_time_constants"
        " / identification.settle_window_s, what the verdict needs with a margin)",
    )
    growth: Annotated[float, Field(gt=1, le=10)] = Field(2.0, description="factor a step up")
    backoff: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.7, description="factor when the position guard turns the signal back"
    )
    interval_s: Positive | None = Field(
        None, description="s at each amplitude (null: identification.pe_window_s)"
    )


class ExcitationConfig(StrictModel):
    kind: Literal["steps", "prbs", "multisine", "none"] = "steps"
    amplitude: Annotated[float, Field(ge=0, allow_inf_nan=False)] | Literal["auto"] = Field(
        0.5, description="|u| <= amplitude, the drive's input unit; auto: found while running"
    )
    auto_amplitude: AutoAmplitudeConfig = AutoAmplitudeConfig()
    min_level_fraction: Annotated[float, Field(ge=0, le=1)] = 0.3
    dwell_s: tuple[Positive, Positive] = (0.5, 2.0)
    frequencies_hz: list[Positive] = Field(default_factory=lambda: [0.1, 0.23, 0.47, 0.9, 1.7])
    ramp_in_s: NonNegative = 1.0
    seed: int = Field(
        1,
        ge=0,
        description="of the random step levels and dwells, the PRBS and the multisine phases (several drives: + each drive's index)",
    )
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

    def settings(self, auto_start: float = 0.0) -> ExcitationSettings:
        """The runtime settings; with ``amplitude: auto`` the search's first amplitude,
        ``auto_start`` (see :meth:`RunConfig.amplitude_search`)."""
        amplitude = auto_start if self.amplitude == "auto" else self.amplitude
        return settings_of(self, ExcitationSettings, amplitude=amplitude)
