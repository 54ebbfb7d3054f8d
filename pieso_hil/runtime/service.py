"""``pieso-hil run``: the hardware-in-the-loop identification service.

Wires a drive (``drivers``), the identification pipeline, safety and the sinks, and owns time:

    configure (feedback readable, no motion) -> first feedback -> activate (commands allowed)
    -> read-update-write loop on absolute deadlines -> deactivate (zero, disabled) -> close

Every exit path, exceptions and signals included, passes through ``deactivate``. Results are
written atomically at the end, and periodically by a worker while the loop runs.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from drivers.protocols import protocol
from drivers.base import Lifecycle
from drivers.errors import BusError, CommandRefused

from pieso_hil.config import RunConfig
from pieso_hil.core.excitation import Excitation, ExcitationSettings
from pieso_hil.core.formula import compile_vector
from pieso_hil.core.identification import ConvergenceMonitor, ConvergenceSettings, ExcitationMonitor
from pieso_hil.runtime.clock import DeadlineClock, RealtimeSettings, apply_realtime
from pieso_hil.core.observer import PIESO, ObserverDiverged
from pieso_hil.core.pipeline import Identification, Pipeline, Snapshot
from pieso_hil.runtime.results import new_run_dir, versions, write_json, write_yaml
from pieso_hil.runtime.safety import Fault, SafetyMonitor, SafetySettings

__all__ = ["RunOutcome", "build_pipeline", "drive_for", "identified_document", "Service", "EXIT_CODES"]

log = logging.getLogger(__name__)

#: s to wait after a stop for the heartbeat that names a drive fault (PME1R, ODrive: 10 Hz)
HEARTBEAT_WAIT_S = 0.25

#: Exit codes of ``pieso-hil run`` (README, "Exit codes").
EXIT_CODES = {"completed": 0, "converged": 0, "remote stop": 0, "fault": 1, "config": 3, "results": 4, "SIGINT": 130, "SIGTERM": 143}


def build_pipeline(config: RunConfig) -> Pipeline:
    """The identification pipeline of a run config: observer, excitation, monitors, command bound."""
    obs_cfg = config.observer
    settings = obs_cfg.run_settings()
    regressor = compile_vector(obs_cfg.regressor or [], obs_cfg.order, "observer.regressor")
    observer = PIESO(settings, regressor, obs_cfg.z0, obs_cfg.theta0)
    normalization = (settings.max_rate, settings.normalization_floor) if settings.law == "normalized" else None
    ident_cfg = config.identification
    monitor = ExcitationMonitor(settings.gamma, ident_cfg.pe_window_s, normalization)
    convergence = ConvergenceMonitor(
        ConvergenceSettings(settle_window_s=ident_cfg.settle_window_s, tolerance=ident_cfg.tolerance, min_time_constants=ident_cfg.min_time_constants),
        adapting=any(g > 0 for g in settings.gamma),
    )
    identification = Identification(observer, monitor, convergence, config.drive.sample_period_s, ident_cfg.validation_window_s)
    exc = config.excitation
    excitation = Excitation(
        ExcitationSettings(
            kind=exc.kind,
            amplitude=exc.amplitude,
            min_level_fraction=exc.min_level_fraction,
            dwell_s=tuple(exc.dwell_s),
            frequencies_hz=tuple(exc.frequencies_hz),
            ramp_in_s=exc.ramp_in_s,
            seed=exc.seed,
            position_window=tuple(exc.position_window) if exc.position_window else None,
            guard_lookahead_s=exc.guard_lookahead_s,
            guard_level_fraction=exc.guard_level_fraction,
        )
    )
    return Pipeline(identification, excitation, config.safety.max_command, obs_cfg.input_delay_ticks)


@dataclass(frozen=True)
class TickRecord:
    """What every sink is offered once per tick (after the command went out)."""

    tick: int
    loop_time_s: float  # tick * period, s since the loop started
    lateness_s: float  # of this tick's wake-up
    snapshot: Snapshot


CONTROL_COMMANDS = ("start", "stop", "freeze", "resume", "excitation")


@dataclass
class SampleCounts:
    new: int = 0
    lost: int = 0
    repeated: int = 0
    rejected: int = 0
    non_positive_dt: int = 0


@dataclass
class RunOutcome:
    reason: str  # completed, converged, fault, SIGINT, SIGTERM
    run_dir: Path | None
    fault: Fault | None
    identified: dict[str, Any]
    run: dict[str, Any]
    exit_code: int = 0
    warnings: list[str] = field(default_factory=list)
    #: the result documents by file name when they could not be written (a full or read-only
    #: disk mid-run): the CLI prints them, so the identified parameters are not lost
    unsaved: dict[str, dict[str, Any]] | None = None


def drive_for(config: RunConfig, bus: Any = None) -> Any:
    """The config's drive on its own bus (``bus`` None: opened from ``config.bus``) or on ``bus``."""
    drive = config.drive
    return protocol(drive.protocol)(
        dict(config.bus) if bus is None else None,
        bus=bus,
        node_id=drive.node_id,
        input_limit=drive.input_limit,
        sample_period=drive.sample_period_s,
        activate_timeout=drive.activate_timeout_s,
    )


class Service:
    """One run of the service. ``run()`` returns a :class:`RunOutcome`; it never leaves the drive active."""

    def __init__(self, config: RunConfig, duration_s: float | None = None, out_dir: Path | None = None, status: Any = None) -> None:
        self.config = config
        self.duration_s = duration_s if duration_s is not None else config.duration_s
        self.results_root = out_dir if out_dir is not None else Path(config.results.dir)
        self.pipeline = build_pipeline(config)
        self.regressor = self.pipeline.identification.observer.regressor  # compiled once, by build_pipeline
        period = 1.0 / config.loop.rate_hz
        self.clock = DeadlineClock(period, config.loop.max_catch_up)
        self.safety = SafetyMonitor(
            SafetySettings(
                max_command=config.safety.max_command,
                feedback_timeout_ticks=config.safety.feedback_timeout_ticks,
                loop_period_s=period,
                position_window=tuple(config.safety.position_window) if config.safety.position_window else None,
                max_velocity=config.safety.max_velocity,
                max_send_failures=config.safety.max_send_failures,
            )
        )
        self.counts = SampleCounts()
        self.status = status
        self.drive: Any = None
        self.emulator: Any = None
        self.run_dir: Path | None = None
        self._stop_reason: str | None = None
        self._lock = threading.Lock()
        self._latest: Snapshot | None = None
        self._started_wall = time.time()
        self._commands_sent = 0
        self._zero_sent_at_stop: bool | None = None
        self._warnings: list[str] = []
        self._traceback: str | None = None
        self.true_parameters: tuple[float, ...] | None = None
        self.sinks: list[Any] = []
        self._tick_sinks: list[Any] = []
        self.can_recorder: Any = None
        self.control_log: list[dict[str, Any]] = []
        self._actions: queue.SimpleQueue[tuple[str, dict[str, Any]]] = queue.SimpleQueue()
        self.pipeline.paused = config.control.enabled and config.control.start_paused

    @property
    def stop_reason(self) -> str | None:
        """Why the loop was asked to stop (SIGINT, SIGTERM, remote stop, converged), None if not."""
        return self._stop_reason

    # -- signals -----------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        """Ask the loop to end at its next tick (thread- and signal-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.request_stop(signal.Signals(signum).name)

    # -- the run -----------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        self.run_dir = new_run_dir(self.results_root, self.config.drive.name)  # fails before any bus opens
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)} if threading.current_thread() is threading.main_thread() else {}
        writer = _PeriodicWriter(self, self.config.results.periodic_s)
        # workers (results writer, sinks, an in-process emulator) hand the GIL back to the loop
        # within 1 ms instead of CPython's default 5 ms
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, 0.001))
        try:
            self._start_emulator()
            self.drive = drive_for(self.config)
            self._warnings += apply_realtime(RealtimeSettings(**self.config.loop.realtime.model_dump(exclude={"cpu_affinity"}), cpu_affinity=tuple(self.config.loop.realtime.cpu_affinity) if self.config.loop.realtime.cpu_affinity else None))
            versions()  # slow the first time: look it up before the loop, not in a worker during it
            self._open_sinks()
            self._open_recordings()
            self.drive.configure()
            first = self._wait_first_feedback()
            if first is not None and self._stop_reason is None:
                self.drive.activate()
                writer.start()
                if self.status is not None:
                    self.status.start(self)
                self._loop(first)
        except ObserverDiverged as error:
            self.safety.report(self._t(), "observer_diverged", str(error))
        except Exception as error:  # the motor is stopped below whatever happened
            self._traceback = traceback.format_exc()  # for run.json: the user sees one line
            self.safety.report(self._t(), "exception", f"{type(error).__name__}: {error}")
        finally:
            self._shutdown()
            writer.stop()
            self._close_sinks()
            if self.status is not None:
                self.status.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            sys.setswitchinterval(switch_interval)
        return self._finish()

    def _t(self) -> float:
        return self.clock.stats.ticks * self.clock.period_s

    def _start_emulator(self) -> None:
        if self.config.emulator is None:
            return
        import can

        from sim.config import EmulatorConfig, load_emulator_config
        from sim.emulator import Emulator

        ref = self.config.emulator
        emulator_config = load_emulator_config(ref.config) if ref.config else EmulatorConfig.model_validate({"bus": dict(self.config.bus)})
        update: dict[str, Any] = {"protocol": self.config.drive.protocol, "node_id": self.config.drive.node_id}
        if ref.seed is not None:
            update["seed"] = ref.seed
        emulator_config = emulator_config.model_copy(update=update)
        bus = can.Bus(**{**self.config.bus, "receive_own_messages": False})
        self.emulator = Emulator(emulator_config, bus)
        self.true_parameters = tuple(float(v) for v in self.emulator.true_parameters)
        self.emulator.start()

    def _wait_first_feedback(self) -> Any:
        deadline = time.monotonic() + self.config.safety.first_feedback_timeout_s
        while time.monotonic() < deadline and self._stop_reason is None:
            result = self.drive.read()
            self._count(result)
            if result.drive_fault:
                self.safety.check_drive(0.0, result.drive_fault)
                return None
            if result.feedback is not None:
                return result.feedback
            time.sleep(self.config.drive.sample_period_s / 4)
        if self._stop_reason is None:
            self.safety.report(0.0, "no_feedback", f"no feedback from the drive within {self.config.safety.first_feedback_timeout_s:g} s of configure")
        return None

    def _count(self, result: Any) -> None:
        c = self.counts
        c.new += result.new_samples
        c.lost += result.lost_samples
        c.repeated += result.repeated_samples
        c.rejected += result.rejected_frames

    def _loop(self, first: Any) -> None:
        pipeline, safety, clock, drive = self.pipeline, self.safety, self.clock, self.drive
        ticks_total = math.inf if self.duration_s is None else int(round(self.duration_s * self.config.loop.rate_hz))
        self._tick_sinks = [sink for sink in self.sinks if sink is not self.can_recorder]
        newest_received = first.received_at
        last_sample_tick = 0
        command = 0.0
        pipeline.sent(0.0)  # activate left the drive holding zero
        clock.start()
        stop_converged = self.config.identification.stop_when_converged
        while clock.stats.ticks < ticks_total:
            lateness = clock.wait()
            if self._stop_reason is not None:
                break
            t = self._t()
            try:
                result = drive.read()
            except BusError as error:  # the interface went down, the adapter vanished
                safety.report(t, "bus_error", str(error))
                clock.done(lateness)
                break
            self._count(result)
            now = time.monotonic()
            fault = safety.check_drive(t, result.drive_fault)
            if fault is None and drive.state is Lifecycle.FAULT:  # e.g. its status left "enabled"
                fault = safety.report(t, "drive_fault", drive.last_error or "the drive left its enabled state")
            newest = None
            # every new sample is observed, in order, with the command the drive held over its
            # interval; the next command is decided once, from the newest
            for sample in result.samples if fault is None else ():
                newest_received = sample.received_at
                last_sample_tick = clock.stats.ticks_run
                fault = safety.check_state(t, sample.position, sample.velocity)
                if fault is not None:
                    break
                use = pipeline.take_sample(sample.sample_time, sample.position, sample.velocity, sample.counter, drive.sample_period, drive.enabled_sample(sample))
                if use == "not advanced":
                    self.counts.non_positive_dt += 1
                elif use != "waiting":
                    newest = sample
            if fault is None:
                fault = safety.check_feedback(t, now, newest_received, clock.stats.ticks_run - last_sample_tick)
            if fault is not None:
                clock.done(lateness)
                break
            if newest is not None:
                command = pipeline.decide(newest.sample_time, newest.position, newest.velocity)
            command = safety.clamp(command)
            try:
                drive.command(command)
                pipeline.sent(drive.wire_value(command))
                self._commands_sent += 1
                fault = safety.sent(True, t)
            except CommandRefused as error:  # not a bus failure: the drive is no longer ACTIVE
                fault = safety.report(t, "drive_fault", str(error))
            except Exception as error:  # python-can raises its own errors; the count decides
                fault = safety.sent(False, t, f"{type(error).__name__}: {error}")
            snapshot = pipeline.identification.snapshot(pipeline.command)  # as the wire carries it
            self._latest = snapshot
            if self._tick_sinks:
                record = TickRecord(clock.stats.ticks, t, lateness, snapshot)
                for sink in self._tick_sinks:
                    sink.offer(record)
            clock.done(lateness)
            if not self._actions.empty():
                self._apply_actions()
            if fault is not None:
                break
            if stop_converged and pipeline.identification.convergence.verdict == "converged":
                self.request_stop("converged")

    # -- sinks and remote control --------------------------------------------------------------
    def _open_sinks(self) -> None:
        from pieso_hil.sinks.factory import build_sinks

        self.sinks = build_sinks(self)
        for sink in self.sinks:
            sink.open()

    def _open_recordings(self) -> None:
        """The run's config copy, its CAN traffic and its per-tick estimates (README, 'Replay')."""
        from pieso_hil.runtime.results import write_yaml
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
            trajectory = TrajectoryRecorder(self.run_dir / "trajectory.csv", list(settings.parameter_names), settings.order)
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
            if isinstance(sink, (CanRecorder, TrajectoryRecorder)) and sink.errors:  # counted until its worker ended
                problems.insert(0, f"{sink.errors} batch(es) not written, the last: {sink.last_error}")
            if problems and isinstance(sink, (CanRecorder, TrajectoryRecorder)):
                # a recording whose writes failed (a full disk) is cut short: say which file, once
                self._warnings.append(f"sink {name}: {sink.path.name} is incomplete: " + "; ".join(problems))
            elif problems:
                self._warnings.append(f"sink {name}: " + "; ".join(problems))

    def handle_control(self, command: str, payload: dict[str, Any] | None) -> dict[str, Any]:
        """Validate a remote-control request (any thread) and queue it for the loop.

        Returns ``{"accepted": bool, "reason": str}``; nothing reaches the motor before the loop
        applies it at its next tick, after the same clamps as every command.
        """
        payload = {} if payload is None else payload
        if command not in CONTROL_COMMANDS:
            return {"accepted": False, "reason": f"unknown command {_shown(command)} (allowed: {', '.join(CONTROL_COMMANDS)})"}
        if not isinstance(payload, dict):
            return {"accepted": False, "reason": "arguments must be a JSON object"}
        if command == "excitation":
            reason = self._check_excitation(payload)
            if reason:
                return {"accepted": False, "reason": reason}
        elif payload and command != "stop":
            return {"accepted": False, "reason": f"{command} takes no arguments, got {_shown(sorted(payload, key=str))}"}
        entry = {"command": command, "arguments": payload, "t_s": round(self._t(), 6), "wall_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.control_log.append(entry)
        if command == "stop":
            self.request_stop("remote stop")
        else:
            self._actions.put((command, payload))
        return {"accepted": True, "reason": "stopping" if command == "stop" else "queued for the next tick"}

    def _check_excitation(self, payload: dict[str, Any]) -> str:
        allowed = {"amplitude", "kind"}
        unknown = sorted(set(payload) - allowed, key=str)  # keys of any type (the Python API)
        if unknown:
            return f"excitation: unknown argument(s) {_shown(unknown)} (allowed: {sorted(allowed)})"
        if "kind" in payload and payload["kind"] not in ("steps", "prbs", "multisine", "none"):
            return f"excitation.kind: {_shown(payload['kind'])} is not one of steps, prbs, multisine, none"
        if "amplitude" in payload:
            amplitude = payload["amplitude"]
            limit = self.config.safety.max_command
            # JSON integers have any length: math.isfinite(10**400) raises OverflowError, so only
            # floats are asked; an int is finite and compares exactly at any size
            if isinstance(amplitude, bool) or not isinstance(amplitude, (int, float)) or (isinstance(amplitude, float) and not math.isfinite(amplitude)) or amplitude < 0:
                return f"excitation.amplitude: must be a finite number >= 0 {self.config.input_unit}, got {_shown(amplitude)}"
            if amplitude > limit:
                return f"excitation.amplitude: {_shown(amplitude) if isinstance(amplitude, int) else format(amplitude, 'g')} {self.config.input_unit} exceeds safety.max_command {limit:g} {self.config.input_unit}"
        return ""

    def _apply_actions(self) -> None:
        from dataclasses import replace

        while not self._actions.empty():
            command, payload = self._actions.get()
            observer = self.pipeline.identification.observer
            if command == "freeze":
                observer.freeze()
            elif command == "resume":
                observer.resume()
            elif command == "start":
                self.pipeline.paused = False
            elif command == "excitation":
                excitation = self.pipeline.excitation
                excitation.settings = replace(excitation.settings, **payload)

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
                self._warnings.append(f"deactivate: {error}")
            self._zero_sent_at_stop = deactivated
            if not deactivated:
                self._warnings.append(f"deactivate: the zero command or the disable could not be sent ({self.drive.last_error}); the drive's own watchdog stops the motor")
            self._complete_drive_fault()
            try:
                self.drive.close()
            except Exception as error:
                self._warnings.append(f"close: {error}")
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
                named = replace(fault, bits=bits, message=f"the drive reports fault bits 0x{bits:x} (seen first as: {fault.message})")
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

    # -- results -----------------------------------------------------------------------------
    def identified_document(self, validation: bool = True) -> dict[str, Any]:
        """The identified model as in ``identified.yaml`` (``validation`` adds the fit: slower)."""
        return identified_document(self.config, self.pipeline.identification, self.regressor, self.true_parameters, validation)

    def run_document(self, reason: str | None) -> dict[str, Any]:
        stats = self.clock.stats.summary()
        return {
            "schema": 1,
            "drive": self.config.drive.name,
            "protocol": self.config.drive.protocol,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._started_wall)),
            "reason": reason,
            "fault": None if self.safety.fault is None else self.safety.fault.as_dict(),
            "faults": [f.as_dict() for f in self.safety.history],
            "loop": {**stats, "rate_hz": self.config.loop.rate_hz},
            "samples": vars(self.counts) | {"processed": self.pipeline.identification.samples},
            "commands": {
                "sent": self._commands_sent,
                "clamped": self.safety.clamped,
                "non_finite": self.safety.non_finite_commands,
                "send_failures": self.safety.send_failures_total,
                "last_decided": self.pipeline.command,  # the loop's last; the stop then sends zero
                "zero_sent_at_stop": self._zero_sent_at_stop,  # None while running; False: left to the drive's watchdog
            },
            "excitation": self.config.excitation.model_dump(mode="json") | {"guard_activations": self.pipeline.excitation.guard_activations},
            "observer": self.config.observer.model_dump(mode="json"),
            "control": list(self.control_log),
            "emulator": self.emulator.stats_dict() if self.emulator is not None else None,
            "sinks": {getattr(sink, "name", str(i)): sink.stats() for i, sink in enumerate(self.sinks)},
            "warnings": self._warnings,
            "traceback": self._traceback,
            "versions": dict(versions()),
        }

    def write_results(self, reason: str | None, validation: bool = True) -> None:
        if self.run_dir is None:
            return
        with self._lock:
            write_yaml(self.run_dir / "identified.yaml", self.identified_document(validation))
            write_json(self.run_dir / "run.json", self.run_document(reason))

    def _finish(self) -> RunOutcome:
        fault = self.safety.fault
        if fault is not None:
            reason = "fault"
        else:
            reason = self._stop_reason or "completed"
        errors: list[str] = []
        try:
            self.write_results(reason)
        except (OSError, ValueError) as error:
            errors.append(f"results not written to {self.run_dir}: {error}")
        identified = self.identified_document(validation=False)
        outcome = RunOutcome(reason, self.run_dir, fault, identified, self.run_document(reason), EXIT_CODES.get(reason, 1), self._warnings + errors)
        if errors:
            outcome.exit_code = EXIT_CODES["results"] if outcome.exit_code == 0 else outcome.exit_code
            # kept in memory: the files on disk stay the last complete ones (atomic writes)
            outcome.unsaved = {"identified.yaml": self.identified_document(), "run.json": outcome.run}
        return outcome


def _shown(value: Any, limit: int = 80) -> str:
    """A request's value in a one-line refusal: its repr, cut short, whatever its size or type."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"  # repr of a huge int is slow, or refused
    try:
        text = repr(value)
    except Exception:  # a huge int nested inside, a recursive structure
        text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def identified_document(
    config: RunConfig,
    ident: Identification,
    regressor: Any,
    true_parameters: tuple[float, ...] | None = None,
    validation: bool = True,
) -> dict[str, Any]:
    """``identified.yaml``: model form, parameters with units, convergence data, validation."""
    settings = ident.observer.settings
    names, units = list(settings.parameter_names), config.parameter_units
    theta = ident.observer.theta_hat
    convergence = ident.convergence
    parameters: dict[str, Any] = {}
    for i, name in enumerate(names):
        entry: dict[str, Any] = {"value": float(theta[i]), "unit": units[i]}
        if convergence.window_mean is not None and convergence.spread is not None:
            entry["window_mean"] = float(convergence.window_mean[i])
            entry["window_spread"] = float(convergence.spread[i])
        if true_parameters is not None and i < len(true_parameters):
            entry["emulator_true"] = true_parameters[i]
        parameters[name] = entry
    terms = " + ".join(f"{name} {term}" if term != "1" else name for name, term in zip(names, config.observer.regressor or []))
    document: dict[str, Any] = {
        "schema": 1,
        "drive": config.drive.name,
        "model": f"x{settings.order}' = {terms}",
        "state": {"x1": "position, rad (motor shaft)", "x2": "velocity, rad/s"},
        "input": {"name": "u", "unit": config.input_unit, "delay_ticks": config.observer.input_delay_ticks},  # as paired with the samples
        "parameter_names": names,
        "parameters": parameters,
        "convergence": {
            "verdict": convergence.verdict,
            "converged_since_s": convergence.converged_since,
            "excitation_rate_per_s": ident.excitation_monitor.rate,
            "settle_window_s": config.identification.settle_window_s,
            "tolerance": config.identification.tolerance,
            "samples": ident.samples,
        },
    }
    if true_parameters is not None:
        true = np.asarray(true_parameters[: len(theta)])
        document["convergence"]["relative_error_vs_emulator"] = float(np.linalg.norm(theta - true) / np.linalg.norm(true))
    if validation:
        document["validation"] = ident.validation(regressor)
    return document


class _PeriodicWriter:
    """Rewrites the result files every ``period_s`` from a worker thread (never from the loop)."""

    def __init__(self, service: Service, period_s: float) -> None:
        self.service = service
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="results-writer", daemon=True)
        self.failures = 0

    def start(self) -> None:
        self._thread.start()

    def _work(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.service.write_results("running", validation=False)
            except (OSError, ValueError) as error:
                self.failures += 1
                if self.failures == 1:
                    log.warning("periodic results: %s", error)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
