"""Builds the sinks a run config asks for; each sink module knows its own config."""

from __future__ import annotations

from typing import Any

from pieso_hil.sinks.context import RunContext

__all__ = ["build_sinks"]


def build_sinks(service: RunContext, zenoh_session_of: Any = None) -> list[Any]:
    """The sinks of ``service.config.sinks``, not yet opened; ``zenoh_session_of``: the Zenoh sink
    (of another drive of the same run) whose session this drive's shares."""
    sinks: list[Any] = []
    config = service.config.sinks
    if config.zenoh is not None:
        from pieso_hil.sinks.zenoh.sink import ZenohSink

        sinks.append(ZenohSink(config.zenoh, service, zenoh_session_of))
    if config.rerun is not None:
        from pieso_hil.sinks.rerun.sink import RerunSink

        sinks.append(RerunSink(config.rerun, service))
    return sinks
