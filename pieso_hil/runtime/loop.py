"""The control loop: read, update, write, publish on absolute deadlines (as ros2_control's node).

Each tick of :class:`ControlLoop`, over every axis still running (one drive, or ``drives:``):

* **read** every axis (each drains its port of the bus and observes its new samples: a bus that
  several drives share is drained once, by the first read that finds its port empty; axes whose
  observers share a bank, ``loop.observer_bank``, take theirs a bank step for all at a time);
* **update** and **write** every axis: all commands of a tick go out in the same tick;
* **publish** every axis's snapshot to its sinks (never blocking), then apply queued remote
  requests.

A fault ends the loop at once (``safety.on_axis_fault: stop_all``, and always with one drive), or
stops that axis only (``stop_axis``: zeroed and disabled at once, the others go on); the service
then zeroes and disables every drive still enabled.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pieso_hil.runtime.safety import Fault

if TYPE_CHECKING:
    from drivers.base import Feedback
    from pieso_hil.runtime.axis import Axis
    from pieso_hil.runtime.service import Service

__all__ = ["ControlLoop"]


class ControlLoop:
    """The read-update-write-publish cycle of one run; the service owns what it reads and writes."""

    def __init__(self, service: Service) -> None:
        self.service = service
        config = service.config
        self.stop_all = len(service.axes) == 1 or config.safety.on_axis_fault == "stop_all"
        self.round_robin_s = (
            config.excitation.round_robin_s
            if len(service.axes) > 1 and config.excitation.schedule == "round_robin"
            else None
        )

    def run(self, duration_s: float | None) -> None:
        """Tick until ``duration_s`` of loop time, a stop request, or a fault that stops the run."""
        service = self.service
        clock = service.clock
        rate = service.config.loop.rate_hz
        ticks_total = math.inf if duration_s is None else int(round(duration_s * rate))
        stop_converged = service.config.identification.stop_when_converged
        clock.start()
        while clock.stats.ticks < ticks_total:
            lateness = clock.wait(ticks_total)
            if service.stop_reason is not None:
                break
            t = service.loop_time()
            running = [axis for axis in service.axes if axis.stopped is None]
            self._schedule(t, running)
            decided: list[tuple[Axis, Feedback | None]] = []
            stop_run = False
            for axis, (fault, newest) in self._read(t, running):
                if fault is None:
                    decided.append((axis, newest))
                else:
                    stop_run |= self._on_fault(axis, fault)
            if stop_run:
                clock.done(lateness)
                break
            for axis, newest in decided:
                fault = axis.write(t, axis.update(newest), newest)
                if fault is not None:
                    stop_run |= self._on_fault(axis, fault)
            for i, (axis, _) in enumerate(decided):
                # the first drive that ticked carries the loop's figures, so a drive that stopped
                # (stop_axis) hands them on
                axis.publish(t, lateness, of_loop=i == 0)
            clock.done(lateness)
            service.tick_ended.set()
            for axis in running:
                axis.apply_control()
            if stop_run or all(axis.stopped is not None for axis in service.axes):
                break
            if stop_converged and all(
                axis.pipeline.identification.verdict == "converged"
                for axis in service.axes
                if axis.stopped is None
            ):
                service.request_stop("converged")

    def _read(
        self, t: float, running: list[Axis]
    ) -> list[tuple[Axis, tuple[Fault | None, Feedback | None]]]:
        """Every running axis's read, in the axes' order: banked axes a bank step a round."""
        buses = self.service.shared_buses
        for bus in buses:
            bus.begin_read()
        try:
            for axis in self.service.axes:
                if axis.stopped is not None:
                    axis.drain_stopped()
            if not self.service.banks:  # one drive, or fewer of one shape than a bank pays off for
                return [(axis, axis.read(t)) for axis in running]
            read: dict[Axis, tuple[Fault | None, Feedback | None]] = {}
            for group in self.service.banks:
                for axis, fault, newest in group.read(t, running):
                    read[axis] = (fault, newest)
            return [(axis, read[axis] if axis in read else axis.read(t)) for axis in running]
        finally:
            for bus in buses:
                bus.end_read()

    def _on_fault(self, axis: Axis, fault: Fault) -> bool:
        """An axis faulted: True if that stops the run; else it alone is zeroed and disabled now."""
        axis.stopped = fault.code
        if self.stop_all:
            return True
        # the others' commands are due within the period: its fault's bits are named later
        axis.deactivate(axis.config.drive.sample_period_s, wait_for_fault_bits=False)
        return False

    def _schedule(self, t: float, running: list[Axis]) -> None:
        """``round_robin``: the axis whose turn it is excites, the others hold zero."""
        if self.round_robin_s is None or not running:
            return
        turn = running[int(t // self.round_robin_s) % len(running)]
        for axis in running:
            axis.pipeline.resting = axis is not turn
