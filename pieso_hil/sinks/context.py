"""What a sink may read of the run it serves: the seams between the sinks and the service.

:class:`~pieso_hil.runtime.service.Service` implements it; a sink never reaches further into the
service than this (tests pass their own object of this shape).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from pieso_hil.config import RunConfig
    from pieso_hil.core.pipeline import Pipeline
    from pieso_hil.runtime.clock import LoopStats
    from pieso_hil.runtime.safety import SafetyMonitor

__all__ = ["RunContext", "RunView"]


class LoopClock(Protocol):
    @property
    def stats(self) -> LoopStats:
        """The loop's counts and per-tick timings."""


class RunView(Protocol):
    """What a recording sink reads (Rerun; a replay's dashboard provides it too)."""

    @property
    def config(self) -> RunConfig: ...

    @property
    def pipeline(self) -> Pipeline: ...

    @property
    def clock(self) -> LoopClock: ...

    @property
    def run_dir(self) -> Path | None: ...

    @property
    def true_parameters(self) -> tuple[float, ...] | None:
        """The emulated plant's theta (an emulated run only)."""

    @property
    def recording_id(self) -> str | None:
        """The run's id, shared by its drives' recordings (None: the results folder's name)."""


class RunContext(RunView, Protocol):
    """A live run as a serving sink sees it (Zenoh): its safety, counts and state, and requests."""

    @property
    def safety(self) -> SafetyMonitor: ...

    @property
    def counts(self) -> Any:
        """Samples by what became of them (a dataclass: new, lost, repeated, rejected, ...)."""

    @property
    def drive(self) -> Any:
        """The drive (its ``state`` is the lifecycle), None before it is built."""

    @property
    def stop_reason(self) -> str | None: ...

    def end(self) -> tuple[str | None, dict[str, Any] | None]:
        """How the run ended for this drive (so far): its reason, as its run.json gives it, and
        the other drive's fault that stopped it, if one did."""

    def identified_document(self, validation: bool = True) -> dict[str, Any]:
        """The identified model as ``identified.yaml`` has it."""

    def run_record(self) -> dict[str, Any]:
        """This drive's run as the fleet registry records it (reason "running" while it runs)."""

    def handle_control(self, command: str, payload: dict[str, Any] | None) -> dict[str, Any]:
        """A remote-control request; its verdict (any thread)."""
