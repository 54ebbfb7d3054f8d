"""Builds the sinks a run config asks for; each sink module knows its own config."""

from __future__ import annotations

from typing import Any

from pieso_hil.sinks.context import RunContext

__all__ = ["build_sinks"]


def build_sinks(
    service: RunContext,
    zenoh_session_of: Any = None,
    rerun_live_of: Any = None,
    drive_index: int | None = None,
) -> list[Any]:
    """The sinks of ``service.config.sinks``, not yet opened; ``zenoh_session_of``: the Zenoh sink
    (of another drive of the same run) whose session this drive's shares; ``rerun_live_of``: the
    Rerun sink whose live dashboard this drive's joins; ``drive_index``: the drive's place among
    a run's several (None: the run's only drive)."""
    sinks: list[Any] = []
    config = service.config.sinks
    if config.zenoh is not None:
        from pieso_hil.sinks.zenoh.sink import ZenohSink

        sinks.append(ZenohSink(config.zenoh, service, zenoh_session_of))
    if config.rerun is not None:
        from pieso_hil.sinks.rerun.sink import RerunSink

        sinks.append(RerunSink(config.rerun, service, rerun_live_of, drive_index))
    return sinks
