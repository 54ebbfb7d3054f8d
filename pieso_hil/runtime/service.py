"""``pieso-hil run``: the hardware-in-the-loop identification service.

Wires a drive (``drivers``), the identification pipeline, safety and the sinks, and owns time:

    configure (feedback readable, no motion) -> first feedback -> activate (commands allowed)
    -> read-update-write-publish loop on absolute deadlines -> deactivate (zero, disabled) -> close

Every exit path, exceptions and signals included, passes through ``deactivate`` first; the rest
(sinks, workers, signal handlers) unwinds after it, in reverse order of set-up. Results are written
atomically at the end, and periodically by a worker while the loop runs.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any

from drivers.base import Drive, Feedback, ReadResult
from drivers.errors import ConfigureError
from pieso_hil.config import RunConfig
from pieso_hil.core.observer import ObserverDiverged
from pieso_hil.core.pipeline import Snapshot
from pieso_hil.exit_codes import RUN_EXIT, ExitCode
from pieso_hil.runtime.clock import DeadlineClock, realtime
from pieso_hil.runtime.control import RemoteControl
from pieso_hil.runtime.documents import (
    PeriodicWriter,
    RunOutcome,
    identified_document,
    run_document,
)
from pieso_hil.runtime.loop import ControlLoop
from pieso_hil.runtime.model_report import friction_truth
from pieso_hil.runtime.results import new_run_dir, versions, write_json, write_yaml
from pieso_hil.runtime.safety import SafetyMonitor
from pieso_hil.runtime.wiring import build_pipeline, drive_for, start_emulator

__all__ = ["SampleCounts", "Service"]

#: s to wait after a stop for the heartbeat that names a drive fault (PME1R, ODrive: 10 Hz)
HEARTBEAT_WAIT_S = 0.25


@dataclass
class SampleCounts:
    """Feedback samples of a run by what became of them."""

    new: int = 0
    lost: int = 0
    repeated: int = 0
    rejected: int = 0
    non_positive_dt: int = 0


class Service:
    """One run of the service. ``run()`` returns a :class:`RunOutcome`; it never leaves the drive active."""

    def __init__(
        self,
        config: RunConfig,
        duration_s: float | None = None,
        out_dir: Path | None = None,
        status: Any = None,
    ) -> None:
        self.config = config
        self.duration_s = duration_s if duration_s is not None else config.duration_s
        self.results_root = out_dir if out_dir is not None else Path(config.results.dir)
        self.pipeline = build_pipeline(config)
        self.regressor = (
            self.pipeline.identification.observer.regressor
        )  # compiled once, by build_pipeline
        period = 1.0 / config.loop.rate_hz
        self.clock = DeadlineClock(period, config.loop.max_catch_up)
        self.safety = SafetyMonitor(config.safety.settings(loop_period_s=period))
        self.counts = SampleCounts()
        self.status = status
        self.drive: Drive | Any = None
        self.emulator: Any = None
        self.run_dir: Path | None = None
        self.control = RemoteControl(config, self.loop_time, self.request_stop)
        self.started_wall = time.time()
        self.commands_sent = 0
        self.zero_sent_at_stop: bool | None = (
            None  # None while running; False: left to the drive's watchdog
        )
        self.warnings: list[str] = []
        self.traceback: str | None = None  # for run.json: the user sees one line
        self._config_refused = False  # the drive refused its configure (ConfigureError)
        self.true_parameters: tuple[float, ...] | None = None
        self.sinks: list[Any] = []
        self.can_recorder: Any = None
        #: the newest tick's snapshot (the status line and the sinks read it; None before the first)
        self.latest: Snapshot | None = None
        self._stop_reason: str | None = None
        self._lock = threading.Lock()
        self.pipeline.paused = config.control.enabled and config.control.start_paused

    @property
    def stop_reason(self) -> str | None:
        """Why the loop was asked to stop (SIGINT, SIGTERM, remote stop, converged), None if not."""
        return self._stop_reason

    def request_stop(self, reason: str) -> None:
        """Ask the loop to end at its next tick (thread- and signal-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def handle_control(self, command: str, payload: dict[str, Any] | None) -> dict[str, Any]:
        """A remote-control request (any thread): see :class:`RemoteControl`."""
        return self.control.handle(command, payload)

    def loop_time(self) -> float:
        """s of loop time: ticks elapsed times the period."""
        return self.clock.stats.ticks * self.clock.period_s

    def count(self, result: ReadResult) -> None:
        c = self.counts
        c.new += result.new_samples
        c.lost += result.lost_samples
        c.repeated += result.repeated_samples
        c.rejected += result.rejected_frames

    # -- the run -----------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        self.run_dir = new_run_dir(
            self.results_root, self.config.drive.name
        )  # fails before any bus opens
        with contextlib.ExitStack() as unwind:
            self._install_process_hooks(unwind)
            try:
                self.emulator = start_emulator(self.config)
                if self.emulator is not None:
                    self.true_parameters = tuple(float(v) for v in self.emulator.true_parameters)
                    self.true_parameters += friction_truth(self.config, self.emulator.config)
                self.drive = drive_for(self.config)
                self.warnings += unwind.enter_context(
                    realtime(self.config.loop.realtime.settings())
                )
                versions()  # slow the first time: look it up before the loop, not in a worker during it
                unwind.callback(self._close_sinks)
                self._open_sinks()
                self._open_recordings()
                self.drive.configure()
                first = self._wait_first_feedback()
                if first is not None and self._stop_reason is None:
                    # everything slow to start comes before the enable: from the drive's enable to
                    # the loop's first command its watchdog is counting
                    loop = ControlLoop(self, first)
                    writer = PeriodicWriter(
                        lambda: self.write_results("running", validation=False),
                        self.config.results.periodic_s,
                    )
                    writer.start()
                    unwind.callback(writer.stop)
                    if self.status is not None:
                        self.status.start(self)
                        unwind.callback(self.status.stop)
                    self.drive.activate()
                    loop.run(self.duration_s)
            except ObserverDiverged as error:
                self.safety.report(self.loop_time(), "observer_diverged", str(error))
            except ConfigureError as error:  # the drive refused its setup: a config problem, exit 3
                self.safety.report(self.loop_time(), "drive_config", str(error))
                self._config_refused = True
            except Exception as error:  # the motor is stopped below whatever happened
                self.traceback = traceback.format_exc()
                self.safety.report(
                    self.loop_time(), "exception", f"{type(error).__name__}: {error}"
                )
            finally:
                self._shutdown()  # the motor first: zero and disable, before anything else unwinds
        return self._finish()

    def _install_process_hooks(self, unwind: contextlib.ExitStack) -> None:
        """Signals to stop requests; workers yield the GIL to the loop within 1 ms (not CPython's 5)."""
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, 0.001))
        unwind.callback(sys.setswitchinterval, switch_interval)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                unwind.callback(signal.signal, sig, signal.signal(sig, self._on_signal))

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.request_stop(signal.Signals(signum).name)

    def _wait_first_feedback(self) -> Feedback | None:
        deadline = time.monotonic() + self.config.safety.first_feedback_timeout_s
        while time.monotonic() < deadline and self._stop_reason is None:
            result = self.drive.read()
            self.count(result)
            if result.drive_fault:
                self.safety.check_drive(0.0, result.drive_fault)
                return None
            if result.feedback is not None:
                return result.feedback
            time.sleep(self.config.drive.sample_period_s / 4)  # the poll interval of a bounded wait
        if self._stop_reason is None:
            self.safety.report(
                0.0,
                "no_feedback",
                f"no feedback from the drive within {self.config.safety.first_feedback_timeout_s:g} s of configure",
            )
        return None

    # -- sinks ---------------------------------------------------------------------------------
    def _open_sinks(self) -> None:
        from pieso_hil.sinks.factory import build_sinks

        self.sinks = build_sinks(self)
        for sink in self.sinks:
            sink.open()

    def _open_recordings(self) -> None:
        """The run's config copy, its CAN traffic and its per-tick estimates (docs/replay.md)."""
        from pieso_hil.sinks.recording import CanRecorder, TrajectoryRecorder

        assert self.run_dir is not None
        write_yaml(self.run_dir / "config.yaml", self.config.model_dump(mode="json"))
        results = self.config.results
        if results.record_can:
            self.can_recorder = CanRecorder(self.run_dir / results.record_can)
            self.can_recorder.open()
            self.drive.frame_tap = self.can_recorder.tap
            self.sinks.append(self.can_recorder)  # closed with the sinks, after deactivate
        if results.record_trajectory:
            settings = self.pipeline.identification.observer.settings
            trajectory = TrajectoryRecorder(
                self.run_dir / "trajectory.csv", list(settings.parameter_names), settings.order
            )
            trajectory.open()
            self.sinks.append(trajectory)

    def _close_sinks(self) -> None:
        from pieso_hil.sinks.recording import CanRecorder, TrajectoryRecorder

        for sink in self.sinks:
            name = getattr(sink, "name", sink)
            problems = []
            try:
                sink.close()
            except Exception as error:  # a sink that fails to close must not lose the results
                problems.append(f"close failed: {error}")
            if (
                isinstance(sink, (CanRecorder, TrajectoryRecorder)) and sink.errors
            ):  # counted until its worker ended
                problems.insert(
                    0, f"{sink.errors} batch(es) not written, the last: {sink.last_error}"
                )
            if problems and isinstance(sink, (CanRecorder, TrajectoryRecorder)):
                # a recording whose writes failed (a full disk) is cut short: say which file, once
                self.warnings.append(
                    f"sink {name}: {sink.path.name} is incomplete: " + "; ".join(problems)
                )
            elif problems:
                self.warnings.append(f"sink {name}: " + "; ".join(problems))

    # -- the stop ------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        deactivated = True
        if self.drive is not None:
            try:
                deactivated = self.drive.deactivate()
                if not deactivated:  # a full transmit queue drains within a few ms: one more try
                    time.sleep(self.config.drive.sample_period_s)
                    deactivated = self.drive.deactivate()
            except Exception as error:  # deactivate is documented not to raise; belt and braces
                deactivated = False
                self.warnings.append(f"deactivate: {error}")
            self.zero_sent_at_stop = deactivated
            if not deactivated:
                self.warnings.append(
                    f"deactivate: the zero command or the disable could not be sent ({self.drive.last_error}); the drive's own watchdog stops the motor"
                )
            self._complete_drive_fault()
            try:
                self.drive.close()
            except Exception as error:
                self.warnings.append(f"close: {error}")
        if self.emulator is not None:
            if not deactivated:
                self._await_emulator_watchdog()
            self.emulator.stop()
            self.emulator.join(2.0)
            self.emulator.bus.shutdown()

    def _complete_drive_fault(self) -> None:
        """Add the heartbeat's fault bits to a drive fault seen first in a feedback status.

        A drive's status bits say "faulted" up to a heartbeat period before its heartbeat names the
        fault; the bits are latched, so the next heartbeat (after deactivate) still carries them.
        """
        fault = self.safety.fault
        if fault is None or fault.code != "drive_fault" or fault.bits is not None:
            return
        deadline = time.monotonic() + HEARTBEAT_WAIT_S
        while time.monotonic() < deadline:
            try:
                bits = self.drive.read().drive_fault
            except Exception:  # the bus is gone: report what is known
                return
            if bits:
                named = replace(
                    fault,
                    bits=bits,
                    message=f"the drive reports fault bits 0x{bits:x} (seen first as: {fault.message})",
                )
                self.safety.fault = named
                self.safety.history = [named if f is fault else f for f in self.safety.history]
                return
            time.sleep(self.config.drive.sample_period_s / 2)  # the poll interval of a bounded wait

    def _await_emulator_watchdog(self) -> None:
        """The zero could not be sent: let the in-process emulator's watchdog act before stopping it,
        as the real drive's would (its stats in run.json then show the motor stopped by it)."""
        timeout = self.emulator.config.timing.watchdog_timeout + 0.2
        deadline = time.monotonic() + timeout
        while self.emulator.running and self.emulator.stats.enabled and time.monotonic() < deadline:
            time.sleep(0.005)  # the poll interval of a bounded wait

    # -- results -------------------------------------------------------------------------------
    def identified_document(self, validation: bool = True) -> dict[str, Any]:
        """The identified model as in ``identified.yaml`` (``validation`` adds the fit: slower)."""
        return identified_document(
            self.config,
            self.pipeline.identification,
            self.regressor,
            self.true_parameters,
            validation,
        )

    def run_document(self, reason: str | None) -> dict[str, Any]:
        return run_document(self, reason)

    def write_results(self, reason: str | None, validation: bool = True) -> None:
        if self.run_dir is None:
            return
        with self._lock:
            write_yaml(self.run_dir / "identified.yaml", self.identified_document(validation))
            write_json(self.run_dir / "run.json", self.run_document(reason))

    def _finish(self) -> RunOutcome:
        fault = "config" if self._config_refused else "fault"  # config: the drive refused its setup
        reason = fault if self.safety.fault is not None else (self._stop_reason or "completed")
        errors: list[str] = []
        try:
            self.write_results(reason)
        except (OSError, ValueError) as error:
            errors.append(f"results not written to {self.run_dir}: {error}")
        identified = self.identified_document(validation=False)
        exit_code = RUN_EXIT.get(reason, ExitCode.FAILURE)
        outcome = RunOutcome(
            reason,
            self.run_dir,
            self.safety.fault,
            identified,
            self.run_document(reason),
            int(exit_code),
            self.warnings + errors,
        )
        if errors:
            outcome.exit_code = (
                int(ExitCode.RESULTS) if exit_code == ExitCode.OK else outcome.exit_code
            )
            # kept in memory: the files on disk stay the last complete ones (atomic writes)
            outcome.unsaved = {
                "identified.yaml": self.identified_document(),
                "run.json": outcome.run,
            }
        return outcome
