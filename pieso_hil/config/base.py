"""The config models' shared parts: strict models, number types, YAML loading with one-line errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
)

from pieso_hil.errors import ConfigError, format_validation_error, load_yaml_mapping

Formula = str | float
Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


def _yaml_switch(value: Any) -> Any:
    # YAML 1.1 reads an unquoted on/off as true/false: they mean the words
    if isinstance(value, bool):
        return "on" if value else "off"
    return value


#: auto, on or off; YAML's booleans (an unquoted on/off) are on and off
AutoOnOff = Annotated[Literal["auto", "on", "off"], BeforeValidator(_yaml_switch)]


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
