"""Config of the Zenoh sink (``sinks.zenoh`` in a run config); kept apart so configs load without zenoh.

The Zenoh session itself is configured by a Zenoh JSON5 file (``config``); the fields here say what
the sink publishes and how often, and may override the file's mode and endpoints.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from pieso_hil.sinks.zenoh.keys import (
    DEFAULT_CONFIG,
    ZenohConfigError,
    check_config_file,
    check_endpoint,
)

__all__ = ["ZenohSinkConfig"]


class ZenohSinkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    config: str = Field(
        DEFAULT_CONFIG,
        description="Zenoh JSON5 config (read from the working directory, then the project root)",
    )
    mode: Literal["peer", "client"] | None = Field(
        None, description="override the file's mode (client: through a router)"
    )
    listen: list[str] | None = Field(
        None, description="override the file's listen endpoints, e.g. [tcp/127.0.0.1:7447]"
    )
    connect: list[str] | None = Field(
        None, description="override the file's connect endpoints, e.g. [tcp/127.0.0.1:7447]"
    )
    state_decimation: Annotated[int, Field(ge=1, le=10000)] = Field(
        1, description="publish state every Nth tick (1: at the loop rate)"
    )
    params_hz: Annotated[float, Field(gt=0, le=1000)] = Field(
        10.0, description="rate of pieso/<drive>/params, Hz (at most the loop rate)"
    )
    status_hz: Annotated[float, Field(gt=0, le=100)] = Field(
        1.0, description="rate of pieso/<drive>/status, Hz"
    )
    queue_capacity: Annotated[int, Field(ge=1, le=1_000_000)] = Field(
        512,
        description="ticks held for the publishing worker; beyond it the oldest is dropped and counted",
    )
    wait_for_subscriber_s: Annotated[float, Field(ge=0, le=600)] = Field(
        0.0,
        description="before the drive is configured, wait up to this long for a subscriber of state (0: do not wait)",
    )
    registry_wait_s: Annotated[float, Field(ge=0, le=3600)] = Field(
        0.0,
        description="at the run's end, wait up to this long for a fleet registry to store each drive's record (0: publish it and wait for none; docs/registry.md)",
    )

    @field_validator("config")
    @classmethod
    def _readable(cls, value: str) -> str:
        try:
            check_config_file(value)
        except ZenohConfigError as error:
            raise ValueError(str(error)) from None
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: list[str] | None, info: object) -> list[str] | None:
        listen = getattr(info, "field_name", "") == "listen"
        for endpoint in value or []:
            try:
                check_endpoint(endpoint, listen=listen)
            except ZenohConfigError as error:
                raise ValueError(str(error)) from None
        return value
