"""Builds the sinks a run config asks for; each sink module knows its own config."""

from __future__ import annotations

from typing import Any

__all__ = ["build_sinks"]


def build_sinks(service: Any) -> list[Any]:
    """The sinks of ``service.config.sinks``, not yet opened."""
    sinks: list[Any] = []
    config = service.config.sinks
    if getattr(config, "zenoh", None) is not None:
        from pieso_hil.sinks.zenoh.sink import ZenohSink

        sinks.append(ZenohSink(config.zenoh, service))
    if getattr(config, "rerun", None) is not None:
        from pieso_hil.sinks.rerun.sink import RerunSink

        sinks.append(RerunSink(config.rerun, service))
    return sinks
