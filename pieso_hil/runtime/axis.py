"""One drive of a run: its driver, pipeline, safety and sinks, and its part of every tick.

The run (:class:`~pieso_hil.runtime.service.Service`) owns time, the bus connections and the
order of a tick; an :class:`Axis` does one drive's share of it:

* **read**: drain its port, observe every new sample in order (with the command the drive held
  over its interval), check the drive, the state window and the feedback watchdog;
* **update**: decide the next command from the newest sample, clamp it;
* **write**: send it (a refusal or a failed send is counted; the count decides);
* **publish**: offer the tick's snapshot to its sinks (never blocking).

It is also what its sinks see of the run (:class:`~pieso_hil.sinks.context.RunContext`).
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.base import Drive, Feedback, Lifecycle, ReadResult
from drivers.errors import BusError, CommandRefused
from pieso_hil.config import RunConfig
from pieso_hil.core.observer import ObserverDiverged
from pieso_hil.core.pipeline import ObserverStep, SampleUse, Snapshot, TickRecord
from pieso_hil.runtime.control import RemoteControl
from pieso_hil.runtime.documents import config_sha256, identified_document
from pieso_hil.runtime.model_report import MODEL_CHECK_REUSE_S, model_check_section
from pieso_hil.runtime.safety import Fault, SafetyMonitor
from pieso_hil.runtime.wiring import build_pipeline

if TYPE_CHECKING:
    from pieso_hil.runtime.clock import DeadlineClock
    from pieso_hil.runtime.service import Service

__all__ = ["HEARTBEAT_WAIT_S", "Axis", "SampleCounts"]

#: s to wait after a stop for the heartbeat that names a drive fault (PME1R, ODrive: 10 Hz)
HEARTBEAT_WAIT_S = 0.25


@dataclass
class SampleCounts:
    """Feedback samples of a drive by what became of them."""

    new: int = 0
    lost: int = 0
    repeated: int = 0
    rejected: int = 0
    non_positive_dt: int = 0
    #: observed with the input the drive reported applying (ODrive's Get_Torques), not the command
    drive_reported_input: int = 0
    #: new before the run's first sample: read while waiting for the first feedback, or before
    #: the drive reported itself enabled
    before_enabled: int = 0


#: observer.bandwidth times the drive's sample period above which a run warns: a varying interval
#: then slows the observer's decay well below its design (docs/observer.md)
BANDWIDTH_TIMES_PERIOD = 1.0


class Axis:
    """One drive in the run's loop; ``config`` is its own (a ``drives:`` entry merged, or the run's)."""

    def __init__(self, config: RunConfig, run: Service) -> None:
        self.config = config
        self._run = run
        self.name = config.drive.name
        self.run_id = uuid.uuid4().hex  # this drive's run, as the fleet registry keys it
        #: of its config.yaml, computed once: run.json is written again every results.periodic_s
        self.config_sha256 = config_sha256(config)
        self.pipeline = build_pipeline(config)
        self.regressor = self.pipeline.identification.observer.regressor  # compiled once
        #: (observer time, section) of the last model check (``identified_document``)
        self._model_check: tuple[float, dict[str, Any] | None] | None = None
        self.safety = SafetyMonitor(config.safety.settings(loop_period_s=run.clock.period_s))
        self.counts = SampleCounts()
        self.control = RemoteControl(
            config, run.loop_time, lambda reason: run.request_stop(reason, through=self.name)
        )
        self.pipeline.paused = config.control.enabled and config.control.start_paused
        self.drive: Drive | Any = None
        self.emulator: Any = None  # the emulated drive serving this axis, if any
        self.true_parameters: tuple[float, ...] | None = None
        self.run_dir: Path | None = None
        self.sinks: list[Any] = []
        self.can_recorder: Any = None
        self.commands_sent = 0
        #: None while running; False: the zero could not be sent (left to the drive's watchdog)
        self.zero_sent_at_stop: bool | None = None
        self.warnings: list[str] = []
        product = config.observer.bandwidth * config.drive.sample_period_s
        if product > BANDWIDTH_TIMES_PERIOD:
            # every sample's poles are placed, but products of different intervals' error matrices
            # decay slower, unstable from about 2.5 (docs/observer.md, "Bandwidth against ...")
            self.warnings.append(
                f"observer.bandwidth {config.observer.bandwidth:g} rad/s times the sample period"
                f" {config.drive.sample_period_s:g} s is {product:.3g}, above"
                f" {BANDWIDTH_TIMES_PERIOD:g}: a lost or late sample slows the observer's decay,"
                " and from about 2.5 can make it unstable"
            )
        #: the newest tick's snapshot (the status line and the sinks read it; None before the first)
        self.latest: Snapshot | None = None
        #: None while the axis takes part in the loop; then why it left (its fault, or the run's end)
        self.stopped: str | None = None
        #: monotonic s until which a stopped axis's reads may still name its fault's bits
        self._fault_bits_until: float | None = None
        self.newest_received = 0.0  # host s of the newest sample
        self.last_sample_tick = 0  # ticks_run when the newest sample arrived
        self.command = 0.0  # the last decided command, held until a new sample decides another
        self._publish_to: list[Any] = []

    # -- what its sinks see (RunContext) -------------------------------------------------------
    @property
    def clock(self) -> DeadlineClock:
        return self._run.clock

    @property
    def stop_reason(self) -> str | None:
        return self._run.stop_reason

    def end(self) -> tuple[str | None, dict[str, Any] | None]:
        """How the run ended for this drive (so far), as its run.json says: its reason, and the
        other drive's fault that stopped it, if one did."""
        from pieso_hil.runtime.documents import axis_reason, stopped_by

        run = self._run
        return axis_reason(run, self, run.run_reason()), stopped_by(run, self)

    @property
    def recording_id(self) -> str | None:
        """The run folder's name: every drive's Rerun recording has it."""
        return None if self._run.run_dir is None else self._run.run_dir.name

    def identified_document(self, validation: bool = True) -> dict[str, Any]:
        """The identified model as in ``identified.yaml``: ``validation`` adds the fit and checks
        the model afresh (the final documents); without, the last model check that judged is
        reused for :data:`MODEL_CHECK_REUSE_S` s (the periodic ones)."""
        ident = self.pipeline.identification
        checked = self._model_check
        if (
            validation
            or checked is None
            or not 0.0 <= ident.observer.t - checked[0] <= MODEL_CHECK_REUSE_S
            # one that had too few samples to judge is made again: the first judgement at once
            or (checked[1] or {}).get("verdict") == "not enough data"
        ):
            checked = self._model_check = (
                ident.observer.t,
                model_check_section(self.config, ident, self.regressor),
            )
        return identified_document(
            self.config, ident, self.regressor, self.true_parameters, validation, checked[1]
        )

    def run_record(self) -> dict[str, Any]:
        """This drive's run as the fleet registry records it (reason "running" while it runs)."""
        from pieso_hil.registry.record import run_record
        from pieso_hil.runtime.documents import run_document

        return run_record(
            self.identified_document(validation=False), run_document(self._run, self, "running")
        )

    def handle_control(self, command: str, payload: dict[str, Any] | None) -> dict[str, Any]:
        """A remote-control request for this drive (any thread): see :class:`RemoteControl`; a
        stopped drive's loop applies nothing more, so only ``stop`` (the run's) is accepted."""
        ended = self.stopped or ("the run ended" if self.zero_sent_at_stop is not None else None)
        if ended is not None and command != "stop":
            # "queued for the next tick" would be false: no tick applies it any more
            return {
                "accepted": False,
                "reason": f"{self.name} has stopped ({ended}): only stop is accepted",
            }
        return self.control.handle(command, payload)

    # -- set-up ----------------------------------------------------------------------------------
    def count(self, result: ReadResult) -> None:
        c = self.counts
        c.new += result.new_samples
        c.lost += result.lost_samples
        c.repeated += result.repeated_samples
        c.rejected += result.rejected_frames

    def start(self, first: Feedback) -> None:
        """The loop starts: ``first`` is the newest feedback, activate left the drive at zero."""
        self.newest_received = first.received_at
        self.pipeline.sent(0.0)
        self._publish_to = [sink for sink in self.sinks if sink is not self.can_recorder]

    # -- the tick ----------------------------------------------------------------------------------
    def read(self, t: float) -> tuple[Fault | None, Feedback | None]:
        """Drain the bus and observe every new sample; the fault that stops this axis, if any, and
        the newest sample the pipeline used."""
        fault, samples, now = self.drain(t)
        newest = None
        # every new sample is observed, in order, with the command the drive held over its
        # interval; the next command is decided once, from the newest
        for sample in samples if fault is None else ():
            taken = self.begin(t, sample)
            if isinstance(taken, Fault):
                return taken, newest
            if isinstance(taken, ObserverStep):
                try:
                    self.pipeline.identification.observer.step(
                        taken.position, taken.u_held, taken.dt
                    )
                except ObserverDiverged as error:
                    return self.diverged(t, error), None
                taken = self.pipeline.end_sample(taken)
            if self.used(sample, taken):
                newest = sample
        return fault or self.check_feedback(t, now), newest

    def drain(self, t: float) -> tuple[Fault | None, tuple[Feedback, ...], float]:
        """Read the drive: the fault it reports, if any, its new samples and when (monotonic s)."""
        drive, safety = self.drive, self.safety
        try:
            result = drive.read()
        except BusError as error:  # the interface went down, the adapter vanished
            return safety.report(t, "bus_error", str(error)), (), time.monotonic()
        self.count(result)
        now = time.monotonic()
        fault = safety.check_drive(t, result.drive_fault)
        if fault is None and drive.state is Lifecycle.FAULT:  # e.g. its status left "enabled"
            fault = safety.report(
                t, "drive_fault", drive.last_error or "the drive left its enabled state"
            )
        return fault, tuple(result.samples), now

    def begin(self, t: float, sample: Feedback) -> Fault | SampleUse | ObserverStep:
        """A new sample up to the observer's step: the state check's fault, what became of the
        sample, or the step the observer is to take (then :meth:`Pipeline.end_sample`)."""
        self.newest_received = sample.received_at
        self.last_sample_tick = self.clock.stats.ticks_run
        fault = self.safety.check_state(t, sample.position, sample.velocity)
        if fault is not None:
            return fault
        return self.pipeline.begin_sample(
            sample.sample_time,
            sample.position,
            sample.velocity,
            sample.counter,
            self.drive.sample_period,
            self.drive.enabled_sample(sample),
            sample.applied_input,
            sample.stamp,
        )

    def used(self, sample: Feedback, use: SampleUse) -> bool:
        """Count what became of a sample; True if the pipeline used it."""
        if use == "not advanced":
            self.counts.non_positive_dt += 1
        elif use == "waiting":
            self.counts.before_enabled += 1
        else:
            if use == "observed" and sample.applied_input is not None:
                self.counts.drive_reported_input += 1
            return True
        return False

    def diverged(self, t: float, error: ObserverDiverged) -> Fault:
        return self.safety.report(t, "observer_diverged", str(error))

    def check_feedback(self, t: float, now: float) -> Fault | None:
        """The feedback watchdog, after the samples read at ``now`` (monotonic s)."""
        return self.safety.check_feedback(
            t, now, self.newest_received, self.clock.stats.ticks_run - self.last_sample_tick
        )

    def update(self, newest: Feedback | None) -> float:
        """The command to send: decided from the newest sample (else the last one held), clamped."""
        if newest is not None:
            self.command = self.pipeline.decide(
                newest.sample_time, newest.position, newest.velocity
            )
        command = self.safety.clamp(self.command)
        # as the wire carries it (float32, whole per mille): within the bound there too
        self.command = self.drive.wire_within(command, self.safety.settings.max_command)
        return self.command

    def write(self, t: float, command: float, answers: Feedback | None = None) -> Fault | None:
        """Send ``command``, :meth:`update`'s (as the wire carries it; decided from the sample
        ``answers``, if any); the fault a refusal or too many failed sends make, if any."""
        safety, drive = self.safety, self.drive
        try:
            drive.command(command)
            latency = None  # how long after its sample was taken the command went out (bus stamps)
            if answers is not None and answers.stamp is not None and drive.sent_stamp is not None:
                latency = self.pipeline.command_latency(
                    drive.sent_stamp, answers.sample_time, answers.stamp
                )
            self.pipeline.sent(command, latency)  # update's: the wire value already
            self.commands_sent += 1
            return safety.sent(True, t)
        except CommandRefused as error:  # not a bus failure: the drive is no longer ACTIVE
            return safety.report(t, "drive_fault", str(error))
        except Exception as error:  # python-can raises its own errors; the count decides
            return safety.sent(False, t, f"{type(error).__name__}: {error}")

    def publish(self, t: float, lateness: float, of_loop: bool = True) -> None:
        """Offer the tick's snapshot (the command as the wire carries it) to every sink;
        ``of_loop``: this drive's record carries the loop's figures (see :class:`TickRecord`)."""
        snapshot = self.pipeline.identification.snapshot(self.pipeline.command)
        self.latest = snapshot
        if self._publish_to:
            record = TickRecord(self.clock.stats.ticks, t, lateness, snapshot, of_loop)
            for sink in self._publish_to:
                sink.offer(record)

    def apply_control(self) -> None:
        """Remote requests queued since the last tick (the loop's thread)."""
        if self.control.pending():
            self.control.apply(self.pipeline)

    # -- the stop ------------------------------------------------------------------------------
    def deactivate(self, sample_period_s: float, wait_for_fault_bits: bool = True) -> bool:
        """Zero and disable the drive (one more try after a full transmit queue); True if sent.

        ``wait_for_fault_bits``: wait up to :data:`HEARTBEAT_WAIT_S` for the heartbeat that names a
        drive fault's bits; False (an axis stopped while the others run on): the loop's later reads
        of it name them (:meth:`drain_stopped`), so its tick waits for nothing.
        """
        if self.drive is None:
            return True
        try:
            deactivated = bool(self.drive.deactivate())
            if not deactivated:  # a full transmit queue drains within a few ms: one more try
                time.sleep(sample_period_s)
                deactivated = bool(self.drive.deactivate())
        except Exception as error:  # deactivate is documented not to raise; belt and braces
            deactivated = False
            self.warnings.append(f"deactivate: {error}")
        self.zero_sent_at_stop = deactivated
        if not deactivated:
            self.warnings.append(
                f"deactivate: the zero command or the disable could not be sent ({self.drive.last_error}); the drive's own watchdog stops the motor"
            )
        if wait_for_fault_bits:
            self.complete_drive_fault()
        elif self._fault_unnamed():
            self._fault_bits_until = time.monotonic() + HEARTBEAT_WAIT_S
        return deactivated

    def drain_stopped(self) -> None:
        """A tick's read of an axis stopped while others run: its frames taken (none pile up on a
        shared bus) and, for a while after its stop, its fault named by the bits of a heartbeat."""
        if self.drive is None:
            return
        try:
            bits = self.drive.read().drive_fault
        except Exception:  # its bus failed after its stop: nothing more to learn from it
            self._fault_bits_until = None
            return
        if self._fault_bits_until is None:
            return
        if bits:
            self._name_fault_bits(bits)
        if bits or time.monotonic() >= self._fault_bits_until:
            self._fault_bits_until = None

    def _fault_unnamed(self) -> bool:
        fault = self.safety.fault
        return fault is not None and fault.code == "drive_fault" and fault.bits is None

    def _name_fault_bits(self, bits: int) -> None:
        fault = self.safety.fault
        assert fault is not None
        named = replace(
            fault,
            bits=bits,
            message=f"the drive reports fault bits 0x{bits:x} (seen first as: {fault.message})",
        )
        self.safety.fault = named
        self.safety.history = [named if f is fault else f for f in self.safety.history]

    def close_drive(self) -> None:
        if self.drive is None:
            return
        try:
            self.drive.close()
        except Exception as error:
            self.warnings.append(f"close: {error}")
        failures = getattr(self.drive, "tap_failures", 0)
        if failures:  # the frames went out and were read: only their recording lacks them
            self.warnings.append(
                f"{self.config.results.record_can or 'the CAN recording'} is incomplete: {failures}"
                f" frame(s) not recorded (its tap raised {self.drive.last_tap_error})"
            )

    def complete_drive_fault(self) -> None:
        """Add the heartbeat's fault bits to a drive fault seen first in a feedback status.

        A drive's status bits say "faulted" up to a heartbeat period before its heartbeat names the
        fault; the bits are latched, so the next heartbeat (after deactivate) still carries them.
        """
        if not self._fault_unnamed():
            return
        deadline = time.monotonic() + HEARTBEAT_WAIT_S
        while time.monotonic() < deadline:
            try:
                bits = self.drive.read().drive_fault
            except Exception:  # the bus is gone: report what is known
                return
            if bits:
                self._name_fault_bits(bits)
                return
            time.sleep(self.config.drive.sample_period_s / 2)  # the poll interval of a bounded wait
