"""The PME1R joint as a drive on a CAN bus: physics + drive state machine + protocol personality.

Personalities: ``pme1r`` (``drivers/pme1r.dbc``, input V) and ``odrive`` (CANSimple, input Nm).
The drive state machine is shared: DISABLED -> ENABLED on request; any latched fault (watchdog,
invalid command, amplifier fault) zeroes the input and disables until cleared. Its own watchdog
zeroes the input ``timing.watchdog_timeout`` s after the last command while enabled.

Time: a discrete-event loop. Received frames, sample instants, heartbeats, the watchdog deadline and
delayed frames are handled in time order, with the physics advanced to each event's time; so a
sample describes the state at its nominal instant even when the thread wakes late (the frame then
leaves late, like bus latency). In real time (``start()``) the clock is ``time.monotonic`` and frame
times come from their stamps; without real time (``advance_to(t)``) time is whatever the caller says.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import can

from drivers.base import clock_pair, host_time
from drivers.dbc import DbcCodec
from drivers.errors import DecodeError
from drivers.odrive import (
    AxisState,
    ControlMode,
    InputMode,
    ODriveAxisError05,
    ODriveCodec,
    ODriveDrive,
    ODriveError,
)
from drivers.pme1r import (
    PME1RCodec,
    PME1RDrive,
    PME1RFault,
    PME1RRequest,
    PME1RState,
    PME1RStatus,
    wrapped,
)
from sim.config import EmulatorConfig
from sim.faults import KNOBS, FaultCounts, FaultInjector
from sim.nonideal import TransportDelay, make_physics

__all__ = ["CONTROL_DBC_PATH", "ControlCodec", "Emulator", "EmulatorStats"]

logger = logging.getLogger(__name__)

CONTROL_DBC_PATH = Path(__file__).with_name("emulator_control.dbc")
VELOCITY_FRAME_LIMIT = 327.67  # rad/s, the PME1R Velocity signal's range
MAX_WAIT = 0.05  # s: the thread wakes at least this often to notice stop()


def receive_all(
    bus: can.BusABC, timeout: float, stop: threading.Event, limit: int
) -> list[can.Message]:
    """Every frame queued on ``bus`` (waiting up to ``timeout`` s for the first; at most ``limit``).

    An interface that went down raises nothing here: a drive keeps running (its watchdog acts), so
    does the emulator; it waits a little (or until ``stop``) instead of spinning.
    """
    frames: list[can.Message] = []
    try:
        frame = bus.recv(timeout)
        while frame is not None and len(frames) < limit:
            frames.append(frame)
            frame = bus.recv(0.0)
    except (can.CanError, OSError):
        if not frames and timeout > 0:
            stop.wait(min(timeout, 0.01))
    return frames


class ControlCodec(DbcCodec):
    """The sim-only control/status frames (29-bit ids, not node-shifted)."""

    def __init__(self) -> None:
        super().__init__(CONTROL_DBC_PATH)

    def control(self, knob: str, value: float, target: int) -> can.Message:
        """A SimControl frame setting ``knob`` (one of :data:`sim.faults.KNOBS`) on node ``target``."""
        return self.encode(
            "SimControl", {"Knob": KNOBS.index(knob), "Target": target, "Value": value}
        )


@dataclass
class EmulatorStats:
    """What the emulated drive saw and did (a snapshot; times on the emulator's clock, s)."""

    commands_received: int = 0
    commands_flagged: int = 0  # non-finite or beyond the input range: never applied
    commands_ignored: int = 0  # valid, but the drive was not enabled (or not in torque mode)
    command_sequence_gaps: int = 0  # PME1R: commands lost on the way, from the Sequence signal
    last_command: float | None = None
    last_command_at: float | None = None
    max_abs_command: float = 0.0  # largest finite |command| received, V or Nm (applied or not)
    max_command_gap: float = (
        0.0  # longest interval between commands while enabled, s (emulator clock)
    )
    enabled: bool = False
    #: when the drive last enabled: the host's loop starts just after, so loop time + enabled_at
    #: is the emulator's time (a loaded host's start-up does not shift it)
    enabled_at: float | None = None
    faults: int = 0  # PME1RFault bits (the generic set for both personalities)
    applied_input: float = 0.0  # V or Nm actually applied to the plant
    watchdog_trips: int = 0
    watchdog_tripped_at: float | None = None
    samples: int = 0
    rejected_frames: int = 0  # frames with this drive's ids that did not decode
    crashed: bool = False
    fault_counts: FaultCounts = field(default_factory=FaultCounts)


class Emulator:
    """A PME1R drive emulator on ``bus``; ``start()`` for real time, or ``advance_to(t)`` by hand."""

    def __init__(
        self,
        config: EmulatorConfig,
        bus: can.BusABC,
        *,
        on_crash: Callable[[int], None] | None = None,
    ) -> None:
        self.config = config
        self.bus = bus
        self.physics = make_physics(config.plant, config.nonideal, seed=config.seed)
        self._delay = TransportDelay(config.nonideal.delay_ticks)  # of the feedback, whole samples
        self.faults = FaultInjector(config.faults)
        self.control_codec = ControlCodec()
        self._personality: _Personality = PERSONALITIES[config.protocol](self, config.node_id)
        self._on_crash = on_crash
        self._lock = threading.RLock()
        self._stats = EmulatorStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._now = 0.0
        self._sample_index = 0
        self._next_sample = 0.0
        self._next_heartbeat = 0.0
        self._command = 0.0  # the input the host asked for (applied only while enabled)
        self._enable_at: float | None = None  # an enable request pending (timing.enable_delay), s
        self._frozen_measurement: tuple[float, float] | None = None
        self._last_feedback: list[can.Message] = []  # what frozen_counter repeats
        self._dead = False

    # --- public API ---------------------------------------------------------------------------
    @property
    def true_parameters(self) -> tuple[float, float, float]:
        """``(b, d, q)`` of the plant's rigid approximation in this personality's input unit."""
        return self.physics.rigid_parameters(self._personality.input_unit)

    @property
    def input_unit(self) -> str:
        return self._personality.input_unit

    @property
    def stats(self) -> EmulatorStats:
        with self._lock:
            return replace(self._stats, fault_counts=replace(self.faults.counts))

    def set_fault(self, knob: str, value: float = 1.0) -> None:
        """Change a fault knob now (see :data:`sim.faults.KNOBS`)."""
        with self._lock:
            self.faults.set(knob, value, self._now)

    def start(self) -> None:
        """Run in real time on a daemon thread (100 Hz feedback at absolute deadlines)."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._reset_clock(time.monotonic())
        self._thread = threading.Thread(
            target=self._run, name=f"pme1r-emulator-{self.config.node_id}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Ask the thread to end (the drive goes quiet: like power-off, no goodbye frames).

        Frames already queued on its bus when it notices (the host's last zero and disable) are
        handled first, as by a drive that loses power after they arrived: the stats count every
        command sent before the stop.
        """
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def advance_to(self, t: float) -> None:
        """Without real time: handle the frames queued now, then run every event up to time ``t`` s."""
        if self._thread is not None:
            raise RuntimeError("advance_to: not while the real-time thread runs")
        frames = [(self._now, frame) for frame in self._receive_all(0.0)]
        self._run_until(t, frames)

    def next_event_time(self) -> float:
        """When this drive next acts on its own (sample, heartbeat, watchdog, delayed frame), s."""
        with self._lock:
            return self._next_event()

    def step(self, t: float, frames: list[tuple[float, can.Message]]) -> None:
        """Handle ``frames`` (each with its reception time, s) and run every event up to ``t`` s: the
        entry point of a :class:`sim.rig.EmulatorRig` that reads the bus for several drives."""
        self._run_until(t, [(min(max(at, self._now), t), frame) for at, frame in frames])

    def start_clock(self, now: float) -> None:
        """Start this drive's clock at ``now`` s (the rig's; :meth:`start` does this for its thread)."""
        self._reset_clock(now)

    def owns(self, frame: can.Message) -> bool:
        """Whether ``frame`` is for this drive: one of its node's ids, or a sim-only control frame."""
        return bool(frame.is_extended_id) or self._personality.codec.owns(frame)

    @property
    def dead(self) -> bool:
        """True after a crash (the ``exit`` knob): the drive sends nothing more."""
        return self._dead

    # --- the loop -----------------------------------------------------------------------------
    def _reset_clock(self, now: float) -> None:
        self._now = now
        self._next_sample = now + self.config.timing.sample_period
        self._next_heartbeat = now
        self.faults.rebase(now)

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and not self._dead:
                wait = min(self._next_event(), time.monotonic() + MAX_WAIT) - time.monotonic()
                self._serve(self._receive_all(max(0.0, wait)))
            if not self._dead:
                self._serve(self._receive_all(0.0))  # what arrived before the stop (see stop())
        except Exception:
            logger.exception("emulator thread failed")
            with self._lock:
                self._stats.crashed = True

    def _serve(self, frames: list[can.Message]) -> None:
        """Handle ``frames`` at their reception times and run every event up to now."""
        now, wall = clock_pair()
        self._run_until(
            now, [(min(max(host_time(f, now, wall), self._now), now), f) for f in frames]
        )

    def _receive_all(self, timeout: float) -> list[can.Message]:
        return receive_all(self.bus, timeout, self._stop, 1000)

    def _next_event(self) -> float:
        candidates = [self._next_sample, self._next_heartbeat]
        if self._stats.enabled:
            candidates.append(self._watchdog_deadline())
        if self._enable_at is not None:
            candidates.append(self._enable_at)
        due = self.faults.next_due()
        if due is not None:
            candidates.append(due)
        return min(candidates)

    def _watchdog_deadline(self) -> float:
        last = self._stats.last_command_at
        return (self._now if last is None else last) + self.config.timing.watchdog_timeout

    def _run_until(self, t: float, frames: list[tuple[float, can.Message]]) -> None:
        frames.sort(key=lambda item: item[0])
        index = 0
        with self._lock:
            while not self._dead:
                t_event = self._next_event()
                t_frame = frames[index][0] if index < len(frames) else math.inf
                t_next = min(t_event, t_frame)
                if t_next > t:
                    break
                self._advance_physics(t_next)
                if t_frame <= t_event:
                    self._on_frame(frames[index][1])
                    index += 1
                else:
                    self._on_deadlines()
            if not self._dead:
                self._advance_physics(t)

    def _advance_physics(self, t: float) -> None:
        dt = t - self._now
        if dt > 0:
            if not self._stats.enabled:  # a disabled amplifier drives no current: no offset either
                self.physics.advance_torque(0.0, dt)
            elif self._personality.input_unit == "V":
                self.physics.advance(self._stats.applied_input, dt)
            else:
                self._personality.advance_torque(dt)
            self._now = t

    def _on_deadlines(self) -> None:
        now = self._now
        code = self.faults.exit_due(now)
        if code is not None:
            self._crash(code)
            return
        if self.faults.active("drive_fault", now):
            self._latch(PME1RFault.AMPLIFIER_FAULT)
        if self._stats.enabled and now >= self._watchdog_deadline():
            self._stats.watchdog_trips += 1
            self._stats.watchdog_tripped_at = now
            self._latch(PME1RFault.WATCHDOG_EXPIRED)
        if self._enable_at is not None and now >= self._enable_at:
            self._enable_at = None
            self._enable_now()
        if now >= self._next_sample:
            self._sample()
            self._sample_index += 1
            self._next_sample += self.config.timing.sample_period
        if now >= self._next_heartbeat:
            self._emit(self._personality.heartbeat_frames())
            self._send_raw(self._status_frame())
            self._next_heartbeat += self.config.timing.heartbeat_period
        for frame in self.faults.release(now):
            self._send_raw(frame)

    def _sample(self) -> None:
        measured = (
            self.physics.measure()
        )  # always drawn, so the noise sequence does not depend on faults
        measured = self._delay.push(measured)
        if self.faults.active("frozen_counter", self._now) and self._last_feedback:
            # hung firmware whose CAN mailbox still sends: the same frame, counter included; no new sample
            self._emit([_copy_frame(frame) for frame in self._last_feedback])
            return
        if self.faults.active("frozen", self._now):
            if self._frozen_measurement is None:
                self._frozen_measurement = measured
            measured = self._frozen_measurement
        else:
            self._frozen_measurement = None
        self._stats.samples += 1
        variant = self.faults.invalid_sample()
        if variant is None:
            frames = self._personality.feedback_frames(self._sample_index, *measured)
        else:
            frames = self._personality.invalid_feedback_frames(
                self._sample_index, *measured, variant
            )
        self._last_feedback = frames
        self._emit(frames)

    def _crash(self, code: int) -> None:
        self._dead = True
        self._stats.crashed = True
        logger.warning("emulator crash requested (exit %d)", code)
        if self._on_crash is not None:
            self._on_crash(code)

    # --- drive state machine (shared by the personalities) ------------------------------------
    def _latch(self, fault: int) -> None:
        self._stats.faults |= int(fault)
        self._stats.enabled = False
        self._enable_at = None
        self._stats.applied_input = 0.0

    def _enable(self) -> None:
        """An enable request: in effect ``timing.enable_delay`` s later (a drive's start-up)."""
        delay = self.config.timing.enable_delay
        if delay > 0 and not self._stats.enabled:
            if self._enable_at is None:  # a repeated request does not restart the drive's start-up
                self._enable_at = self._now + delay
            return
        self._enable_now()

    def _enable_now(self) -> None:
        if self._stats.faults or self.faults.active("drive_fault", self._now):
            return  # a drive with latched faults refuses to enable
        self._stats.enabled = True
        self._stats.enabled_at = self._now
        self._stats.last_command_at = self._now  # the watchdog's grace starts at enable
        self._command = 0.0
        self._stats.applied_input = 0.0

    def _disable(self) -> None:
        self._stats.enabled = False
        self._enable_at = None
        self._stats.applied_input = 0.0

    def _clear_faults(self) -> None:
        self._stats.faults = (
            PME1RFault.AMPLIFIER_FAULT if self.faults.active("drive_fault", self._now) else 0
        )

    def _on_command(self, value: float, input_allowed: bool = True) -> None:
        stats = self._stats
        stats.commands_received += 1
        stats.last_command = value
        if math.isfinite(value):
            stats.max_abs_command = max(stats.max_abs_command, abs(value))
        if stats.enabled and stats.last_command_at is not None:
            stats.max_command_gap = max(stats.max_command_gap, self._now - stats.last_command_at)
        limit = (
            self.config.plant.voltage_limit
            if self._personality.input_unit == "V"
            else self.config.plant.torque_limit
        )
        if not math.isfinite(value) or abs(value) > limit:
            stats.commands_flagged += 1
            logger.warning(
                "flagged command %r (limit +-%g %s)", value, limit, self._personality.input_unit
            )
            if stats.enabled:
                self._latch(PME1RFault.COMMAND_INVALID)
            return
        if not stats.enabled or not input_allowed:
            stats.commands_ignored += 1
            return
        stats.last_command_at = self._now
        self._command = value
        stats.applied_input = value

    # --- frames -------------------------------------------------------------------------------
    def _on_frame(self, frame: can.Message) -> None:
        if frame.is_extended_id:
            if self.control_codec.owns(frame) and self.control_codec.name_of(frame) == "SimControl":
                self._on_control(frame)
            return
        try:
            self._personality.on_frame(frame)
        except DecodeError as error:
            self._stats.rejected_frames += 1
            logger.debug("rejected frame: %s", error)

    def _on_control(self, frame: can.Message) -> None:
        try:
            _, signals = self.control_codec.decode(frame)
        except DecodeError:
            return
        if int(signals["Target"]) != self.config.node_id:
            return
        self.faults.set(KNOBS[int(signals["Knob"])], float(signals["Value"]), self._now)

    def _emit(self, frames: list[can.Message]) -> None:
        for frame in frames:
            for out in self.faults.process(frame, self._now):
                self._send_raw(out)

    def _send_raw(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame)
        except can.CanError as error:  # a full queue or a gone peer: a real drive keeps running
            logger.debug("send failed: %s", error)

    def _status_frame(self) -> can.Message:
        s = self._stats
        return self.control_codec.encode(
            "SimStatus",
            {
                "CommandsReceived": s.commands_received % 2**32,
                "FlaggedCommands": min(s.commands_flagged, 65535),
                "WatchdogTrips": min(s.watchdog_trips, 255),
                "Target": self.config.node_id,
            },
        )

    def stats_dict(self) -> dict[str, object]:
        """The stats as plain data (for JSON), with the true parameters."""
        out = asdict(self.stats)
        out["true_parameters"] = list(self.true_parameters)
        out["input_unit"] = self.input_unit
        return out


class _Personality:
    """A protocol as the emulated drive speaks it (frames in, frames out)."""

    input_unit: str
    codec: DbcCodec

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        raise NotImplementedError

    def on_frame(self, frame: can.Message) -> None:
        raise NotImplementedError

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        raise NotImplementedError

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        """A feedback sample with a value outside the protocol's ranges (``variant`` 0..3)."""
        raise NotImplementedError

    def heartbeat_frames(self) -> list[can.Message]:
        raise NotImplementedError

    def advance_torque(self, dt: float) -> None:
        """Advance the enabled plant ``dt`` s under the torque the drive applies (torque input)."""
        raise NotImplementedError


class _PME1RPersonality(_Personality):
    input_unit = PME1RDrive.INPUT_UNIT

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        self.emulator = emulator
        self.codec = PME1RCodec(node_id)
        self._last_sequence: int | None = None
        self._heartbeats = 0
        self._last_rejected = False

    def on_frame(self, frame: can.Message) -> None:
        if not self.codec.owns(frame):
            return
        name, signals = self.codec.decode(frame, check_ranges=False)
        emulator = self.emulator
        if name == "PME1R_Control":
            request = int(signals["Request"])
            if request == PME1RRequest.ENABLE:
                emulator._enable()
            elif request == PME1RRequest.DISABLE:
                emulator._disable()
            elif request == PME1RRequest.CLEAR_FAULTS:
                emulator._clear_faults()
        elif name == "PME1R_Command":
            sequence = int(signals["Sequence"])
            if self._last_sequence is not None:
                emulator._stats.command_sequence_gaps += (sequence - self._last_sequence - 1) % 256
            self._last_sequence = sequence
            flagged_before = emulator._stats.commands_flagged
            emulator._on_command(float(signals["Voltage"]))
            self._last_rejected = emulator._stats.commands_flagged > flagged_before

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        stats = self.emulator._stats
        status = 0
        if stats.enabled:
            status |= PME1RStatus.ENABLED
        if stats.faults:
            status |= PME1RStatus.FAULT
        if stats.faults & PME1RFault.WATCHDOG_EXPIRED:
            status |= PME1RStatus.WATCHDOG_TRIPPED
        if self._last_rejected:
            status |= PME1RStatus.COMMAND_REJECTED
        if abs(stats.applied_input) >= self.emulator.config.plant.voltage_limit:
            status |= PME1RStatus.VOLTAGE_SATURATED
        if abs(velocity) > VELOCITY_FRAME_LIMIT:
            status |= PME1RStatus.VELOCITY_SATURATED
            velocity = math.copysign(VELOCITY_FRAME_LIMIT, velocity)
        position_wrapped = wrapped(position)
        signals = {
            "Position": position_wrapped,
            "Velocity": velocity,
            "Counter": index % 256,
            "Status": int(status),
        }
        return [self.codec.encode("PME1R_Feedback", signals, strict=False)]

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        # the position spans all of int32, so only these are outside the DBC: velocity raw -32768
        # (never sent), status bits 6-7 (always zero)
        (frame,) = self.feedback_frames(index, position, velocity)
        data = bytearray(frame.data)
        if variant in (0, 3):
            data[4:6] = (-32768).to_bytes(2, "little", signed=True)
        if variant in (1, 3):
            data[7] |= 0x40
        if variant == 2:
            data[7] |= 0x80
        frame.data = data
        return [frame]

    def heartbeat_frames(self) -> list[can.Message]:
        stats = self.emulator._stats
        state = (
            PME1RState.FAULT
            if stats.faults
            else PME1RState.ENABLED
            if stats.enabled
            else PME1RState.DISABLED
        )
        self._heartbeats += 1
        signals = {
            "State": int(state),
            "Faults": int(stats.faults),
            "AppliedVoltage": max(-10.0, min(10.0, stats.applied_input)),
            "CommandCount": stats.commands_received % 65536,
            "HeartbeatCounter": self._heartbeats % 256,
        }
        return [self.codec.encode("PME1R_Heartbeat", signals)]


#: a fault only the ODrive personality latches: |velocity| beyond vel_limit_tolerance x vel_limit
#: (a bit above PME1RFault's, in the same latched word)
ODRIVE_OVERSPEED = 0x100

#: the emulator's latched faults as each firmware's heartbeat Axis_Error bits; on 0.5 the axis
#: error names the failed part, whose flag (heartbeat bit 40 motor, 56 controller) is set too
_ODRIVE_ERROR_OF_FAULT: dict[str, dict[int, int]] = {
    "0.6": {
        PME1RFault.WATCHDOG_EXPIRED: ODriveError.WATCHDOG_TIMER_EXPIRED,
        # the emulator's choice for a NaN or oversized setpoint
        PME1RFault.COMMAND_INVALID: ODriveError.MISSING_INPUT,
        PME1RFault.AMPLIFIER_FAULT: ODriveError.DRV_FAULT,
        ODRIVE_OVERSPEED: ODriveError.VELOCITY_LIMIT_VIOLATION,
    },
    "0.5": {
        PME1RFault.WATCHDOG_EXPIRED: ODriveAxisError05.WATCHDOG_TIMER_EXPIRED,
        PME1RFault.COMMAND_INVALID: ODriveAxisError05.CONTROLLER_FAILED,  # the emulator's choice
        PME1RFault.AMPLIFIER_FAULT: ODriveAxisError05.MOTOR_FAILED,  # motor error DRV_FAULT
        ODRIVE_OVERSPEED: ODriveAxisError05.CONTROLLER_FAILED,  # controller error OVERSPEED
    },
}
#: ODrive's torque loop runs at 8 kHz; the limiter is re-evaluated this often, s
LIMITER_STEP = 0.001


class _ODrivePersonality(_Personality):
    """ODrive CANSimple: torque passthrough, encoder estimates every sample, heartbeat, watchdog;
    the torque-mode velocity limiter, the overspeed error and Set_Limits (``config.odrive``)."""

    input_unit = ODriveDrive.INPUT_UNIT

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        self.emulator = emulator
        self.settings = emulator.config.odrive
        self.firmware = self.settings.firmware
        self.codec = ODriveCodec(node_id, self.firmware)
        self.control_mode = ControlMode.POSITION_CONTROL  # ODrive's default after boot
        self.input_mode = InputMode.PASSTHROUGH
        self.vel_limit = self.settings.vel_limit  # turn/s (Set_Limits changes it)
        self.current_lim = self.settings.current_lim  # A (Set_Limits changes it)
        self._last_measurement = (0.0, 0.0)

    def _torque_mode(self) -> bool:
        return (
            self.control_mode == ControlMode.TORQUE_CONTROL
            and self.input_mode == InputMode.PASSTHROUGH
        )

    def limited_torque(self, torque: float, velocity: float) -> float:
        """What ODrive's torque mode applies for setpoint ``torque`` (Nm) at ``velocity`` (rad/s):
        the velocity limiter's band ``(+-vel_limit - vel) * vel_gain``, then the current limit."""
        settings = self.settings
        if settings.enable_torque_mode_vel_limit:
            turns = velocity / (2.0 * math.pi)
            high = (self.vel_limit - turns) * settings.vel_gain
            low = (-self.vel_limit - turns) * settings.vel_gain
            torque = min(max(torque, low), high)
        limit = self.current_lim * settings.torque_constant
        return min(max(torque, -limit), limit)

    def advance_torque(self, dt: float) -> None:
        emulator = self.emulator
        physics, stats = emulator.physics, emulator._stats
        overspeed = self.settings.vel_limit_tolerance * self.vel_limit * 2.0 * math.pi  # rad/s
        while dt > 0:
            h = min(LIMITER_STEP, dt)
            velocity = physics.state.motor_velocity
            if stats.enabled and self.settings.enable_overspeed_error and abs(velocity) > overspeed:
                emulator._latch(ODRIVE_OVERSPEED)
            torque = self.limited_torque(emulator._command, velocity) if stats.enabled else 0.0
            stats.applied_input = torque
            physics.advance_torque(torque, h)
            dt -= h

    def on_frame(self, frame: can.Message) -> None:
        if not self.codec.owns(frame):
            return
        emulator = self.emulator
        if frame.is_remote_frame:  # a request for a cyclic message: answer it now
            name = self.codec.name_of(frame)
            if name == "Get_Encoder_Estimates":
                emulator._send_raw(self._estimates(*self._last_measurement))
            elif name == "Get_Torques":
                emulator._send_raw(self._torques())
            elif name == "Get_Version":
                major, minor, revision = self.settings.version
                version = {
                    "Protocol_Version": 2,
                    "Hw_Version_Major": 4,
                    "Hw_Version_Minor": 4,
                    "Hw_Version_Variant": 0,
                    "Fw_Version_Major": major,
                    "Fw_Version_Minor": minor,
                    "Fw_Version_Revision": revision,
                    "Fw_Version_Unreleased": 0,
                }
                emulator._send_raw(self.codec.encode("Get_Version", version))
            return
        name, signals = self.codec.decode(frame, check_ranges=False)
        if name == "Set_Axis_State":
            state = int(signals["Axis_Requested_State"])
            if state == AxisState.CLOSED_LOOP_CONTROL:
                emulator._enable()
            elif state == AxisState.IDLE:
                emulator._disable()
        elif name == "Set_Controller_Mode":
            self.control_mode = (
                ControlMode(int(signals["Control_Mode"]))
                if int(signals["Control_Mode"]) in ControlMode._value2member_map_
                else ControlMode.VOLTAGE_CONTROL
            )
            self.input_mode = (
                InputMode.PASSTHROUGH
                if int(signals["Input_Mode"]) == InputMode.PASSTHROUGH
                else InputMode.INACTIVE
            )
        elif name == "Set_Input_Torque":
            emulator._on_command(float(signals["Input_Torque"]), input_allowed=self._torque_mode())
        elif name == "Set_Limits":
            velocity, current = float(signals["Velocity_Limit"]), float(signals["Current_Limit"])
            if math.isfinite(velocity) and velocity > 0 and math.isfinite(current) and current > 0:
                self.vel_limit, self.current_lim = velocity, current
        elif name == "Clear_Errors":
            emulator._clear_faults()

    def _estimates(self, position: float, velocity: float) -> can.Message:
        two_pi = 2.0 * math.pi
        return self.codec.encode(
            "Get_Encoder_Estimates",
            {"Pos_Estimate": position / two_pi, "Vel_Estimate": velocity / two_pi},
            strict=False,
        )

    def _torques(self) -> can.Message:
        # Torque_Target: the controller's torque after its limiting, what the motor is asked for now
        emulator = self.emulator
        velocity = emulator.physics.state.motor_velocity
        enabled = emulator._stats.enabled
        target = self.limited_torque(emulator._command, velocity) if enabled else 0.0
        signals = {"Torque_Target": target, "Torque_Estimate": emulator.physics.state.motor_torque}
        return self.codec.encode("Get_Torques", signals, strict=False)

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        self._last_measurement = (position, velocity)
        frames = [self._estimates(position, velocity)]
        if self.firmware == "0.6" and self.settings.torques_msg:
            frames.append(self._torques())  # after the estimates: ODrive's cyclic messages go by id
        return frames

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        # float32 estimates can carry what a scaled integer cannot: NaN, infinities, 2e5 rev/s
        frames = self.feedback_frames(index, position, velocity)
        data = bytearray(frames[0].data)
        offset, value = ((0, math.nan), (4, math.inf), (0, -math.inf), (4, 2e5))[variant]
        data[offset : offset + 4] = struct.pack("<f", value)
        frames[0].data = data
        return frames

    def heartbeat_frames(self) -> list[can.Message]:
        stats = self.emulator._stats
        error = 0
        for fault, bit in _ODRIVE_ERROR_OF_FAULT[self.firmware].items():
            if stats.faults & fault:
                error |= int(bit)
        state = AxisState.CLOSED_LOOP_CONTROL if stats.enabled else AxisState.IDLE
        if self.firmware == "0.5":
            motor = bool(stats.faults & PME1RFault.AMPLIFIER_FAULT)
            controller = bool(stats.faults & (PME1RFault.COMMAND_INVALID | ODRIVE_OVERSPEED))
            signals = {
                "Axis_Error": error,
                "Axis_State": int(state),
                "Motor_Error_Flag": int(motor),
                "Encoder_Error_Flag": 0,
                "Controller_Error_Flag": int(controller),
                "Trajectory_Done_Flag": 1,
            }
        else:
            signals = {
                "Axis_Error": error,
                "Axis_State": int(state),
                "Procedure_Result": 0,
                "Trajectory_Done_Flag": 1,
            }
        return [self.codec.encode("Heartbeat", signals)]


def _copy_frame(frame: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        data=bytes(frame.data),
        dlc=frame.dlc,
    )


#: the emulator's protocol personalities, by ``drive.protocol`` (:data:`drivers.protocols.PROTOCOLS`)
PERSONALITIES: dict[str, type[_Personality]] = {
    "pme1r": _PME1RPersonality,
    "odrive": _ODrivePersonality,
}
