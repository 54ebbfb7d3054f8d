"""Bringing a run's drives up, after each is configured: every drive's first feedback (a bounded
wait), then the enables in turn.

A drive that reports a fault, or stays silent past ``safety.first_feedback_timeout_s``, is a fault
of its safety monitor and the run goes no further; a stop asked meanwhile ends the wait quietly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers.base import Feedback

if TYPE_CHECKING:
    from pieso_hil.runtime.axis import Axis

__all__ = ["activate", "wait_first_feedback"]


def wait_first_feedback(
    axes: list[Axis], timeout_s: float, poll_s: float, stopping: Callable[[], bool]
) -> list[Feedback] | None:
    """Every drive's first feedback, polled every ``poll_s`` s for at most ``timeout_s`` s; None
    after a fault, the time-out or a stop (``stopping()`` true)."""
    deadline = time.monotonic() + timeout_s
    firsts: list[Feedback | None] = [None] * len(axes)
    while time.monotonic() < deadline and not stopping():
        for index, axis in enumerate(axes):
            result = axis.drive.read()
            axis.count(result)
            axis.counts.before_enabled += result.new_samples
            if result.drive_fault:
                axis.safety.check_drive(0.0, result.drive_fault)
                return None
            if result.feedback is not None:
                firsts[index] = result.feedback
        if all(first is not None for first in firsts):
            return [first for first in firsts if first is not None]
        time.sleep(poll_s)  # the poll interval of a bounded wait
    if not stopping():
        for axis, first in zip(axes, firsts):
            if first is None:
                axis.safety.report(
                    0.0,
                    "no_feedback",
                    f"no feedback from the drive within {timeout_s:g} s of configure",
                )
    return None


def activate(axes: list[Axis]) -> None:
    """Enable the drives in turn; those already enabled are fed zero while the next enables."""
    enabled: list[Axis] = []

    def feed() -> None:
        for axis in enabled:
            try:
                axis.drive.command(0.0)
            except Exception:  # the loop's first tick counts a failed send and reports it
                pass

    for axis in axes:
        axis.drive.activate(feed if enabled else None)
        enabled.append(axis)
