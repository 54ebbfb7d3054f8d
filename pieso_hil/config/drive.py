"""``drive``: which drive, on which protocol and node, and its identity for the registry."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    Field,
)

from drivers.base import ACTIVATE_TIMEOUT_S
from drivers.protocols import PROTOCOLS
from pieso_hil.config.base import Positive, StrictModel
from pieso_hil.drive_options import Cia402Config
from pieso_hil.sinks.zenoh.keys import RESERVED_DRIVE_NAMES


def _known_protocol(name: str) -> str:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r} (known: {', '.join(PROTOCOLS)})")
    return name


#: a protocol of :data:`drivers.protocols.PROTOCOLS`
ProtocolName = Annotated[str, AfterValidator(_known_protocol)]


def _not_reserved(name: str) -> str:
    if name in RESERVED_DRIVE_NAMES:
        raise ValueError(
            f"{name!r} is reserved (pieso/{name}/** is not a drive's key space); choose another name"
        )
    return name


class DriveConfig(StrictModel):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$"), AfterValidator(_not_reserved)] = (
        Field("pme1r-1", description="names results and key expressions")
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
    # strict: "1" or true for a node id is a typo, not the drive at node 1
    node_id: Annotated[int, Field(ge=0, strict=True)] = Field(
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
