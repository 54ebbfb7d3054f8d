"""Pydantic models of the emulator YAML (``configs/emulator/*.yaml``); unknown keys are errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.protocols import check_node_id
from pieso_hil.errors import ConfigError, format_validation_error, load_yaml_mapping
from sim.faults import FaultConfig
from sim.nonideal import NonIdealConfig
from sim.pme1r import PME1RParams

__all__ = ["EmulatorConfig", "TimingConfig", "load_emulator_config"]


class TimingConfig(BaseModel):
    """The drive's clock: feedback and heartbeat periods and its command watchdog, s."""

    model_config = ConfigDict(extra="forbid")

    sample_period: float = Field(0.01, ge=0.001, le=1.0, description="feedback period, s")
    heartbeat_period: float = Field(0.1, ge=0.01, le=10.0, description="heartbeat period, s")
    watchdog_timeout: float = Field(0.1, ge=0.005, le=10.0, description="no command for this long: input zeroed, fault")


class EmulatorConfig(BaseModel):
    """One emulated drive: protocol personality, bus, timing, plant, measurement seed and faults."""

    model_config = ConfigDict(extra="forbid")

    protocol: Literal["pme1r", "odrive"] = "pme1r"  # the personalities of sim.emulator
    node_id: int = Field(1, ge=0, description="0 up to the protocol's highest node id")
    bus: dict[str, Any] = Field(default_factory=lambda: {"interface": "virtual", "channel": "pieso-pme1r"})
    timing: TimingConfig = Field(default_factory=TimingConfig)
    plant: PME1RParams = Field(default_factory=PME1RParams)
    seed: int = Field(0, ge=0, description="seed of the measurement noise")
    faults: FaultConfig = Field(default_factory=FaultConfig)
    nonideal: NonIdealConfig = Field(default_factory=NonIdealConfig, description="a real drive's effects (sim/nonideal.py)")

    @field_validator("bus")
    @classmethod
    def _bus_has_interface(cls, bus: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(bus.get("interface"), str):
            raise ValueError("interface: required, a python-can interface name (socketcan, virtual, remote, ...)")
        return bus

    @model_validator(mode="after")
    def _node_id_fits_protocol(self) -> EmulatorConfig:
        check_node_id(self.protocol, self.node_id)
        return self


def load_emulator_config(path: str | Path) -> EmulatorConfig:
    """Read and validate an emulator YAML; every problem is one :class:`ConfigError` line."""
    data = load_yaml_mapping(path)
    try:
        return EmulatorConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(format_validation_error(error, EmulatorConfig, str(path))) from None
