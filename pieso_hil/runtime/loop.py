"""The control loop: read, update, write, publish on absolute deadlines (as ros2_control's node).

Each tick of :class:`ControlLoop`:

* **read**: drain the bus, observe every new sample in order (with the command the drive held
  over its interval), check the drive, the state window and the feedback watchdog;
* **update**: decide the next command from the newest sample, clamp it;
* **write**: send it (a refusal or a failed send is counted; the count decides);
* **publish**: offer the tick's snapshot to the sinks (never blocking), apply queued remote
  requests.

A fault ends the loop at once; the service then zeroes and disables the drive.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from drivers.base import Feedback, Lifecycle
from drivers.errors import BusError, CommandRefused
from pieso_hil.core.pipeline import TickRecord
from pieso_hil.runtime.safety import Fault

if TYPE_CHECKING:
    from pieso_hil.runtime.service import Service

__all__ = ["ControlLoop"]


class ControlLoop:
    """The read-update-write-publish cycle of one run; the service owns what it reads and writes."""

    def __init__(self, service: Service, first: Feedback) -> None:
        self.service = service
        self.newest_received = first.received_at  # host s of the newest sample
        self.last_sample_tick = 0  # ticks_run when the newest sample arrived
        self.command = 0.0  # the last decided command, held until a new sample decides another
        self._sinks = [sink for sink in service.sinks if sink is not service.can_recorder]

    def run(self, duration_s: float | None) -> None:
        """Tick until ``duration_s`` of loop time, a stop request or a fault."""
        service = self.service
        clock, pipeline = service.clock, service.pipeline
        rate = service.config.loop.rate_hz
        ticks_total = math.inf if duration_s is None else int(round(duration_s * rate))
        stop_converged = service.config.identification.stop_when_converged
        pipeline.sent(0.0)  # activate left the drive holding zero
        clock.start()
        while clock.stats.ticks < ticks_total:
            lateness = clock.wait(ticks_total)
            if service.stop_reason is not None:
                break
            t = service.loop_time()
            fault, newest = self.read(t)
            if fault is not None:
                clock.done(lateness)
                break
            fault = self.write(t, self.update(newest))
            self.publish(t, lateness)
            clock.done(lateness)
            if service.control.pending():
                service.control.apply(pipeline)
            if fault is not None:
                break
            if stop_converged and pipeline.identification.verdict == "converged":
                service.request_stop("converged")

    def read(self, t: float) -> tuple[Fault | None, Feedback | None]:
        """Drain the bus and observe every new sample; the fault that ends the run, if any, and
        the newest sample the pipeline used."""
        service = self.service
        drive, safety, pipeline, clock = (
            service.drive,
            service.safety,
            service.pipeline,
            service.clock,
        )
        try:
            result = drive.read()
        except BusError as error:  # the interface went down, the adapter vanished
            return safety.report(t, "bus_error", str(error)), None
        service.count(result)
        now = time.monotonic()
        fault = safety.check_drive(t, result.drive_fault)
        if fault is None and drive.state is Lifecycle.FAULT:  # e.g. its status left "enabled"
            fault = safety.report(
                t, "drive_fault", drive.last_error or "the drive left its enabled state"
            )
        newest = None
        # every new sample is observed, in order, with the command the drive held over its
        # interval; the next command is decided once, from the newest
        for sample in result.samples if fault is None else ():
            self.newest_received = sample.received_at
            self.last_sample_tick = clock.stats.ticks_run
            fault = safety.check_state(t, sample.position, sample.velocity)
            if fault is not None:
                break
            use = pipeline.take_sample(
                sample.sample_time,
                sample.position,
                sample.velocity,
                sample.counter,
                drive.sample_period,
                drive.enabled_sample(sample),
                sample.applied_input,
            )
            if use == "not advanced":
                service.counts.non_positive_dt += 1
            elif use != "waiting":
                newest = sample
                if use == "observed" and sample.applied_input is not None:
                    service.counts.drive_reported_input += 1
        if fault is None:
            fault = safety.check_feedback(
                t, now, self.newest_received, clock.stats.ticks_run - self.last_sample_tick
            )
        return fault, newest

    def update(self, newest: Feedback | None) -> float:
        """The command to send: decided from the newest sample (else the last one held), clamped."""
        if newest is not None:
            self.command = self.service.pipeline.decide(
                newest.sample_time, newest.position, newest.velocity
            )
        self.command = self.service.safety.clamp(self.command)
        return self.command

    def write(self, t: float, command: float) -> Fault | None:
        """Send ``command``; the fault a refusal or too many failed sends make, if any."""
        service = self.service
        safety = service.safety
        try:
            service.drive.command(command)
            service.pipeline.sent(service.drive.wire_value(command))
            service.commands_sent += 1
            return safety.sent(True, t)
        except CommandRefused as error:  # not a bus failure: the drive is no longer ACTIVE
            return safety.report(t, "drive_fault", str(error))
        except Exception as error:  # python-can raises its own errors; the count decides
            return safety.sent(False, t, f"{type(error).__name__}: {error}")

    def publish(self, t: float, lateness: float) -> None:
        """Offer the tick's snapshot (the command as the wire carries it) to every sink."""
        service = self.service
        snapshot = service.pipeline.identification.snapshot(service.pipeline.command)
        service.latest = snapshot
        if self._sinks:
            record = TickRecord(service.clock.stats.ticks, t, lateness, snapshot)
            for sink in self._sinks:
                sink.offer(record)
