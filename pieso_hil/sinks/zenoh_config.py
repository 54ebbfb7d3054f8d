"""Config of the Zenoh sink (``sinks.zenoh`` in a run config); kept apart so configs load without zenoh."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["ZenohSinkConfig"]


class ZenohSinkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    config: str = "configs/zenoh/loopback.json5"
