"""Pydantic models of the emulator YAML (``configs/emulator/*.yaml``); unknown keys are errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.protocols import check_node_id
from pieso_hil.errors import ConfigError, format_validation_error, load_yaml_mapping
from pieso_hil.paths import RELATIVE_PATHS, project_path
from sim.faults import FaultConfig
from sim.nonideal import NonIdealConfig
from sim.pme1r import PME1RParams

__all__ = ["EmulatorConfig", "ODriveEmulation", "TimingConfig", "load_emulator_config"]


class TimingConfig(BaseModel):
    """The drive's clock: feedback and heartbeat periods and its command watchdog, s."""

    model_config = ConfigDict(extra="forbid")

    sample_period: float = Field(0.01, ge=0.001, le=1.0, description="feedback period, s")
    heartbeat_period: float = Field(0.1, ge=0.01, le=10.0, description="heartbeat period, s")
    watchdog_timeout: float = Field(
        0.1, ge=0.005, le=10.0, description="no command for this long: input zeroed, fault"
    )
    enable_delay: float = Field(
        0.0, ge=0.0, le=10.0, description="an enable request takes effect this much later, s"
    )


class ODriveEmulation(BaseModel):
    """What an ODrive personality runs as: its firmware and the controller settings that bound
    torque mode (ODrive's names and defaults; vel_limit turn/s, vel_gain Nm/(turn/s))."""

    model_config = ConfigDict(extra="forbid")

    firmware: Literal["0.6", "0.5"] = "0.6"
    version: tuple[int, int, int] = Field((0, 6, 10), description="Get_Version's firmware (0.6)")
    vel_limit: float = Field(2.0, gt=0, le=1000, description="controller.config.vel_limit, turn/s")
    vel_gain: float = Field(1.0 / 6.0, gt=0, le=1000, description="vel_gain, Nm/(turn/s)")
    enable_torque_mode_vel_limit: bool = True
    enable_overspeed_error: bool = True
    vel_limit_tolerance: float = Field(1.2, ge=1.0, le=100, description="overspeed: x vel_limit")
    current_lim: float = Field(10.0, gt=0, le=1000, description="motor current limit, A")
    torque_constant: float = Field(0.05, gt=0, le=100, description="motor torque constant, Nm/A")
    torques_msg: bool = Field(True, description="Get_Torques cyclic with the estimates (0.6 only)")


class EmulatorConfig(BaseModel):
    """One emulated drive: protocol personality, bus, timing, plant, measurement seed and faults."""

    model_config = ConfigDict(extra="forbid")

    protocol: Literal["pme1r", "odrive", "cia402"] = "pme1r"  # the personalities of sim.emulator
    node_id: int = Field(1, ge=0, description="0 up to the protocol's highest node id")
    bus: dict[str, Any] = Field(
        default_factory=lambda: {"interface": "virtual", "channel": "pieso-pme1r"}
    )
    timing: TimingConfig = Field(default_factory=TimingConfig)
    plant: PME1RParams = Field(default_factory=PME1RParams)
    seed: int = Field(0, ge=0, description="seed of the measurement noise")
    faults: FaultConfig = Field(default_factory=FaultConfig)
    odrive: ODriveEmulation = Field(default_factory=ODriveEmulation)
    nonideal: NonIdealConfig = Field(
        default_factory=NonIdealConfig, description="a real drive's effects (sim/nonideal.py)"
    )

    @field_validator("bus")
    @classmethod
    def _bus_has_interface(cls, bus: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(bus.get("interface"), str):
            raise ValueError(
                "interface: required, a python-can interface name (socketcan, virtual, remote, ...)"
            )
        return bus

    @model_validator(mode="after")
    def _node_id_fits_protocol(self) -> EmulatorConfig:
        check_node_id(self.protocol, self.node_id)
        return self


def load_emulator_config(path: str | Path) -> EmulatorConfig:
    """Read and validate an emulator YAML (a relative path: :func:`~pieso_hil.paths.project_path`);
    every problem is one :class:`ConfigError` line."""
    found = project_path(path)
    if not found.exists():
        raise ConfigError(f"{path}: no such file ({RELATIVE_PATHS})")
    data = load_yaml_mapping(found)
    try:
        return EmulatorConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(format_validation_error(error, EmulatorConfig, str(path))) from None


def emulator_config_with(
    path: str | Path | None,
    bus: dict[str, Any],
    replace: dict[str, Any],
    sections: dict[str, dict[str, Any] | None],
) -> EmulatorConfig:
    """The emulator YAML at ``path`` (None: the defaults on ``bus``) with top-level fields
    ``replace`` (protocol, node_id, seed) and ``sections`` (plant, faults) merged field by field;
    the result validated as a file would be (:class:`ConfigError` naming the field)."""
    base = load_emulator_config(path) if path else EmulatorConfig.model_validate({"bus": dict(bus)})
    document: dict[str, Any] = base.model_dump() | replace
    for section, fields in sections.items():
        if fields:
            document[section] = {**document[section], **fields}
    try:
        return EmulatorConfig.model_validate(document)
    except ValidationError as error:
        raise ConfigError(format_validation_error(error, EmulatorConfig, "emulator")) from None
