"""Per-protocol options of the run config's ``drive`` section (``drive.cia402``)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.cia402_options import Cia402Options
from drivers.errors import DriveError

__all__ = ["Cia402Config"]

Index = Annotated[int, Field(ge=0x1000, le=0xFFFF, description="an object dictionary index")]
PositiveFinite = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class Cia402Config(BaseModel):
    """What the host asks of a CiA 402 drive; every unit override replaces its objects' reading."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    mode: Literal["auto", "cst", "tq"] = Field(
        "auto", description="cst: mode 10, tq: mode 4, auto: cst if supported"
    )
    rpdo: list[Index] = Field([0x6040, 0x6071], description="RPDO1's objects (sub-index 0)")
    tpdo: list[list[Index]] = Field(
        [[0x6041, 0x6064], [0x606C, 0x6077]], description="TPDO1.. objects, on every SYNC"
    )
    rated_torque_nm: PositiveFinite | None = Field(None, description="instead of 0x6076 (mNm)")
    position_rad_per_unit: PositiveFinite | None = Field(
        None, description="instead of 0x608F and 0x6093"
    )
    velocity_rad_s_per_unit: PositiveFinite | None = Field(
        None, description="instead of 0x608F and 0x6096"
    )
    heartbeat_ms: Annotated[int, Field(ge=1, le=65535)] | None = Field(
        None, description="written to 0x1017"
    )
    heartbeat_timeout_s: PositiveFinite | None = Field(
        None, description="no heartbeat this long: fault (2.5 x 0x1017)"
    )
    eds: str | None = Field(None, description="the drive's EDS file (default: drivers/cia402.eds)")

    def options(self) -> Cia402Options:
        """The driver's options."""
        return Cia402Options(
            mode=self.mode,
            rpdo=tuple(self.rpdo),
            tpdo=tuple(tuple(objects) for objects in self.tpdo),
            rated_torque_nm=self.rated_torque_nm,
            position_rad_per_unit=self.position_rad_per_unit,
            velocity_rad_s_per_unit=self.velocity_rad_s_per_unit,
            heartbeat_ms=self.heartbeat_ms,
            heartbeat_timeout_s=self.heartbeat_timeout_s,
            eds=self.eds,
        )

    @model_validator(mode="after")
    def _usable(self) -> Cia402Config:
        try:
            self.options().check()
        except DriveError as error:
            raise ValueError(str(error).removeprefix("cia402.")) from None
        return self
