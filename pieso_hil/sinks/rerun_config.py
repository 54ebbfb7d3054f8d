"""Config of the Rerun sink (``sinks.rerun`` in a run config); kept apart so configs load without rerun."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

__all__ = ["RerunSinkConfig"]


class RerunSinkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    save: bool = True

    @classmethod
    def from_cli(cls, values: list[str], base: "RerunSinkConfig | None") -> "RerunSinkConfig":
        """The config for ``--rerun MODE`` options (on top of the run config's, if any)."""
        raise ValueError("the Rerun sink is not available yet")
