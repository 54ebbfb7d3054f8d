"""The PME1R joint as a drive on a CAN bus: physics + drive state machine + protocol personality.

Personalities (``sim/personalities/``): ``pme1r`` (``drivers/pme1r.dbc``, input V), ``odrive``
(CANSimple, input Nm) and ``cia402`` (CANopen CiA 402 on a ``canopen`` LocalNode, input Nm; its
plant advances by the cycle period at each of the host's SYNCs).
The drive state machine is shared (:mod:`sim.drive_state`): DISABLED -> ENABLED on request; any
latched fault (watchdog, invalid command, amplifier fault) zeroes the input and disables until
cleared. Its own watchdog zeroes the input ``timing.watchdog_timeout`` s after the last command
while enabled.

Time: a discrete-event loop. Received frames, sample instants, heartbeats, the watchdog deadline and
delayed frames are handled in time order, with the physics advanced to each event's time; so a
sample describes the state at its nominal instant even when the thread wakes late (the frame then
leaves late, like bus latency). In real time (``start()``) the clock is ``time.monotonic`` and frame
times come from their stamps; without real time (``advance_to(t)``) time is whatever the caller says.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import can

from drivers.dbc import DbcCodec
from drivers.errors import DecodeError
from drivers.frame_link import clock_pair, host_time
from sim.config import EmulatorConfig
from sim.drive_state import DriveStateMachine, EmulatorStats
from sim.faults import KNOBS, FaultInjector
from sim.nonideal import TransportDelay, make_physics
from sim.personalities import PERSONALITIES, Personality

__all__ = ["CONTROL_DBC_PATH", "ControlCodec", "Emulator"]

logger = logging.getLogger(__name__)

CONTROL_DBC_PATH = Path(__file__).with_name("emulator_control.dbc")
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
        self._personality: Personality = PERSONALITIES[config.protocol](self, config.node_id)
        #: the drive state machine the personality drives (enable, commands, faults, stats)
        self.machine = DriveStateMachine(config, self.faults, self._personality, lambda: self._now)
        self._on_crash = on_crash
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._now = 0.0
        self._sample_index = 0
        self._next_sample = 0.0
        self._next_heartbeat = 0.0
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
            return replace(self.machine.stats, fault_counts=replace(self.faults.counts))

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
                self.machine.stats.crashed = True

    def _serve(self, frames: list[can.Message]) -> None:
        """Handle ``frames`` at their reception times and run every event up to now."""
        now, wall = clock_pair()
        self._run_until(
            now, [(min(max(host_time(f, now, wall), self._now), now), f) for f in frames]
        )

    def _receive_all(self, timeout: float) -> list[can.Message]:
        return receive_all(self.bus, timeout, self._stop, 1000)

    def _next_event(self) -> float:
        candidates = [self._next_sample, self._next_heartbeat, self.machine.next_deadline()]
        due = self.faults.next_due()
        if due is not None:
            candidates.append(due)
        return min(candidates)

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
            if not self._personality.sync_clock:  # else the SYNCs advance the plant
                self.advance_plant(dt)
            self._now = t

    def advance_plant(self, dt: float) -> None:
        """Advance the plant ``dt`` s under the input the drive applies (none while disabled)."""
        if dt > 0:
            stats = self.machine.stats
            if not stats.enabled:  # a disabled amplifier drives no current: no offset either
                self.physics.advance_torque(0.0, dt)
            elif self._personality.input_unit == "V":
                self.physics.advance(stats.applied_input, dt)
            else:
                self._personality.advance_torque(dt)

    def _on_deadlines(self) -> None:
        now = self._now
        code = self.faults.exit_due(now)
        if code is not None:
            self._crash(code)
            return
        self.machine.on_deadlines(now)
        if now >= self._next_sample:
            if not self._personality.sync_clock:  # CiA 402 samples at the host's SYNC instead
                self.sample()
            self._next_sample += self.config.timing.sample_period
        if now >= self._next_heartbeat:
            self.emit(self._personality.heartbeat_frames())
            self.send_raw(self._status_frame())
            default = self.config.timing.heartbeat_period
            self._next_heartbeat += self._personality.heartbeat_period(default)
        for frame in self.faults.release(now):
            self.send_raw(frame)

    def sample(self) -> None:
        """Sample the shaft now and send the feedback: on the emulator's clock, or at a SYNC."""
        self._send_sample()
        self._sample_index += 1

    def _send_sample(self) -> None:
        measured = (
            self.physics.measure()
        )  # always drawn, so the noise sequence does not depend on faults
        measured = self._delay.push(measured)
        if self.faults.active("frozen_counter", self._now) and self._last_feedback:
            # hung firmware whose CAN mailbox still sends: the same frame, counter included; no new sample
            self.emit([_copy_frame(frame) for frame in self._last_feedback])
            return
        if self.faults.active("frozen", self._now):
            if self._frozen_measurement is None:
                self._frozen_measurement = measured
            measured = self._frozen_measurement
        else:
            self._frozen_measurement = None
        self.machine.stats.samples += 1
        variant = self.faults.invalid_sample()
        if variant is None:
            frames = self._personality.feedback_frames(self._sample_index, *measured)
        else:
            frames = self._personality.invalid_feedback_frames(
                self._sample_index, *measured, variant
            )
        self._last_feedback = frames
        self.emit(frames)

    def _crash(self, code: int) -> None:
        self._dead = True
        self.machine.stats.crashed = True
        logger.warning("emulator crash requested (exit %d)", code)
        if self._on_crash is not None:
            self._on_crash(code)

    # --- frames -------------------------------------------------------------------------------
    def _on_frame(self, frame: can.Message) -> None:
        if frame.is_extended_id:
            if self.control_codec.owns(frame) and self.control_codec.name_of(frame) == "SimControl":
                self._on_control(frame)
            return
        try:
            self._personality.on_frame(frame)
        except DecodeError as error:
            self.machine.stats.rejected_frames += 1
            logger.debug("rejected frame: %s", error)

    def _on_control(self, frame: can.Message) -> None:
        try:
            _, signals = self.control_codec.decode(frame)
        except DecodeError:
            return
        if int(signals["Target"]) != self.config.node_id:
            return
        self.faults.set(KNOBS[int(signals["Knob"])], float(signals["Value"]), self._now)

    def emit(self, frames: list[can.Message]) -> None:
        """Send ``frames`` through the fault knobs (dropped, delayed, corrupted as they say)."""
        for frame in frames:
            for out in self.faults.process(frame, self._now):
                self.send_raw(out)

    def send_raw(self, frame: can.Message) -> None:
        """Put ``frame`` on the bus as it is, past the fault knobs."""
        try:
            self.bus.send(frame)
        except can.CanError as error:  # a full queue or a gone peer: a real drive keeps running
            logger.debug("send failed: %s", error)

    def _status_frame(self) -> can.Message:
        s = self.machine.stats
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


def _copy_frame(frame: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        data=bytes(frame.data),
        dlc=frame.dlc,
    )
