"""Driver for the PME1R joint drive protocol (``drivers/pme1r.dbc``, described in ``drivers/PROTOCOL.md``).

Input: amplifier voltage, V. Feedback: motor-shaft position (rad) and velocity (rad/s) every 10 ms
with an 8-bit sample counter; the host unwraps the counter (using the reception times to span long
gaps) and the position (which wraps modulo 2^32 counts of 1e-5 rad).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can

from drivers.base import ACTIVATE_TIMEOUT_S, Drive, Feedback, Lifecycle, require_node_id
from drivers.dbc import DbcCodec, Signals
from drivers.errors import DecodeError

__all__ = [
    "DBC_PATH",
    "POSITION_SPAN",
    "PME1RCodec",
    "PME1RDrive",
    "PME1RFault",
    "PME1RRequest",
    "PME1RState",
    "PME1RStatus",
    "SampleTracker",
    "wrapped",
]

DBC_PATH = Path(__file__).with_name("pme1r.dbc")
COUNTER_MODULO = 256
#: The wrap span of the feedback position, rad (2^32 raw counts of 1e-5 rad).
POSITION_SPAN = 2**32 * 1e-5


def wrapped(position: float) -> float:
    """``position`` (rad) as the feedback carries it: in [-POSITION_SPAN/2, POSITION_SPAN/2)."""
    return (position + POSITION_SPAN / 2) % POSITION_SPAN - POSITION_SPAN / 2


#: Samples the counter may run ahead of the reception times (stamp jitter, a sender catching up)
#: before a frame is taken for a corrupted one: a random counter would otherwise be locked onto.
MAX_COUNTER_LEAD = 8
#: Samples in a row whose counters follow each other and the reception times, but not the counter
#: before them, that are the drive's counter started again (the drive restarted; a log joined from
#: two runs), taken up from there; fewer are corrupted frames, rejected (a corrupted counter is
#: followed by the drive's own in the next frame)
RESTART_SAMPLES = 10
#: rad/s: 10x the Velocity signal's range. A position step beyond it over the counter's advance is
#: a corrupted frame, not motion.
MAX_PLAUSIBLE_SPEED = 3276.7


class PME1RRequest(enum.IntEnum):
    DISABLE = 0
    ENABLE = 1
    CLEAR_FAULTS = 2


class PME1RState(enum.IntEnum):
    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class PME1RStatus(enum.IntFlag):
    """Feedback ``Status`` bits."""

    ENABLED = 0x01
    FAULT = 0x02
    WATCHDOG_TRIPPED = 0x04
    COMMAND_REJECTED = 0x08
    VOLTAGE_SATURATED = 0x10
    VELOCITY_SATURATED = 0x20


# plain ints for the test every sample takes (IntFlag arithmetic costs about 1 us a sample)
_ENABLED = PME1RStatus.ENABLED.value
_ENABLED_OR_FAULT = (PME1RStatus.ENABLED | PME1RStatus.FAULT).value


class PME1RFault(enum.IntFlag):
    """Heartbeat ``Faults`` bits, latched until ``CLEAR_FAULTS``."""

    WATCHDOG_EXPIRED = 0x1
    COMMAND_INVALID = 0x2
    AMPLIFIER_FAULT = 0x4


class PME1RCodec(DbcCodec):
    """The PME1R DBC for one node (ids + node_id)."""

    def __init__(self, node_id: int) -> None:
        super().__init__(DBC_PATH, node_offset=require_node_id(node_id, PME1RDrive.HIGHEST_NODE_ID))
        self.node_id = node_id

    def command(self, voltage: float, sequence: int) -> can.Message:
        return self.encode(
            "PME1R_Command", {"Voltage": voltage, "Sequence": sequence % COUNTER_MODULO}
        )

    def request(self, request: PME1RRequest) -> can.Message:
        return self.encode("PME1R_Control", {"Request": int(request)})


class SampleTracker:
    """Unwraps a modular sample counter and classifies each sample as new, lost-after-gap or repeated.

    The expected counter advance since the last new sample is taken from the reception times, so a
    silence longer than half the counter's range is still counted right, within a few periods.
    """

    def __init__(self, modulo: int, period: float) -> None:
        self.modulo = modulo
        self.period = period
        self.extended: int | None = None
        self.last_raw = 0
        self.last_received_at = 0.0

    def advance(self, raw: int, received_at: float) -> tuple[int, float]:
        """``(advance, lead)`` of counter value ``raw`` received at ``received_at``, without accepting it:
        the counter's advance since the last new sample (<= 0: repeated) and how many samples it runs
        ahead of the time elapsed between the receptions."""
        if self.extended is None:
            return 1, 0.0
        half = self.modulo // 2
        signed = (raw - self.last_raw + half) % self.modulo - half  # in [-half, half)
        expected = (received_at - self.last_received_at) / self.period
        wraps = round((expected - signed) / self.modulo) if expected > half else 0
        advance = signed + wraps * self.modulo
        return advance, advance - expected

    def accept(self, raw: int, received_at: float) -> tuple[bool, int]:
        """``(is_new, lost_before_it)`` for counter value ``raw`` received at host time ``received_at``."""
        if self.extended is None:
            self.extended, self.last_raw, self.last_received_at = raw, raw, received_at
            return True, 0
        advance, _ = self.advance(raw, received_at)
        if advance <= 0:
            return False, 0
        self.extended += advance
        self.last_raw, self.last_received_at = raw, received_at
        return True, advance - 1

    def restart(self, raw: int, received_at: float) -> int:
        """Take ``raw`` as the next sample of a counter that started again: the extended count
        runs on by the reception times (at least one sample); the samples lost before it."""
        assert self.extended is not None
        advance = max(1, round((received_at - self.last_received_at) / self.period))
        self.extended += advance
        self.last_raw, self.last_received_at = raw, received_at
        return advance - 1


class PME1RDrive(Drive):
    """A PME1R drive on CAN: voltage input, 100 Hz position/velocity feedback, 10 Hz heartbeat.

    ``bus_config`` holds python-can arguments for :func:`drivers.bus.open_bus` (the drive owns and
    closes that bus); alternatively pass an open ``bus`` (shared, not closed by the drive).
    """

    @classmethod
    def codec_for(cls, node_id: int) -> PME1RCodec:
        return PME1RCodec(node_id)

    PROTOCOL = "pme1r"
    INPUT_UNIT = "V"
    INPUT_RANGE = 10.0  # V, the amplifier's input range
    HIGHEST_NODE_ID = 15
    DBC_PATH = DBC_PATH
    INPUT_SIGNAL = ("PME1R_Command", "Voltage")

    def __init__(
        self,
        bus_config: Mapping[str, Any] | None = None,
        *,
        bus: can.BusABC | None = None,
        node_id: int = 1,
        input_limit: float = 10.0,
        sample_period: float = 0.01,
        activate_timeout: float = ACTIVATE_TIMEOUT_S,
    ) -> None:
        super().__init__(
            bus_config,
            bus,
            input_limit=input_limit,
            sample_period=sample_period,
            activate_timeout=activate_timeout,
        )
        self.codec = PME1RCodec(node_id)
        self._sequence = 0
        self._tracker = SampleTracker(COUNTER_MODULO, sample_period)
        #: the rejected samples in a row that follow each other: (their counter, how many, the
        #: newest one's position raw), a restart of the counter once there are RESTART_SAMPLES
        self._restart: tuple[SampleTracker, int, float] | None = None
        #: times the drive's counter started again (a sample taken up after RESTART_SAMPLES)
        self.counter_restarts = 0
        self._position_unwrapped: float | None = None
        self._last_position_raw = 0.0
        self._status = 0

    @property
    def node_id(self) -> int:
        return self.codec.node_id

    # --- Drive hooks --------------------------------------------------------------------------
    def _clear_faults_frame(self) -> can.Message:
        return self.codec.request(PME1RRequest.CLEAR_FAULTS)

    def _enable_frames(self) -> list[can.Message]:
        return [
            self._next_command(0.0),
            self.codec.request(PME1RRequest.ENABLE),
            self._next_command(0.0),
        ]

    def _disable_frames(self) -> list[can.Message]:
        return [self._next_command(0.0), self.codec.request(PME1RRequest.DISABLE)]

    def _input_frame(self, u: float) -> can.Message:
        return self._next_command(u)

    def _next_command(self, voltage: float) -> can.Message:
        frame = self.codec.command(voltage, self._sequence)
        self._sequence = (self._sequence + 1) % COUNTER_MODULO
        return frame

    def _drive_enabled(self) -> bool:
        return self._status_enabled(self._status)

    def _status_enabled(self, status: int) -> bool:
        return status & _ENABLED_OR_FAULT == _ENABLED

    def _drive_fault_bits(self) -> int | None:
        # The heartbeat names the faults; a FAULT status bit in the feedback (seen up to 90 ms earlier)
        # already makes _drive_enabled() false, which is what moves the lifecycle to FAULT.
        return None if self._heartbeat is None else int(self._heartbeat["Faults"])

    def _handle(self, message: can.Message, received_at: float) -> None:
        if not self.codec.owns(message):
            return  # another node's or another protocol's frame
        try:
            name, signals = self.codec.decode(message)
            if name == "PME1R_Feedback":
                self._on_feedback(signals, received_at)
            elif name == "PME1R_Heartbeat":
                self._heartbeat = signals
        except DecodeError:
            self._counts["rejected"] += 1

    def _plausible(self, counter: int, position_raw: float, received_at: float) -> bool:
        """False for a frame that decodes but cannot be the next sample: its counter runs ahead of
        the reception times or its position jumps further than any motion could (a corrupted payload
        that fits the DBC; accepting it would move the counter or the position to a random value)."""
        advance, lead = self._tracker.advance(counter, received_at)
        if self._position_unwrapped is None or advance <= 0:
            return True  # the first sample, or a repeated one (counted as such)
        if lead > MAX_COUNTER_LEAD:
            return False
        step = wrapped(position_raw - self._last_position_raw)
        return abs(step) <= MAX_PLAUSIBLE_SPEED * advance * self.sample_period

    def _restarted(self, counter: int, position_raw: float, received_at: float) -> bool:
        """Whether a sample rejected against the counter so far is the RESTART_SAMPLES-th in a row
        of a counter that started again (then the counter so far is taken up from it)."""
        candidate = self._restart
        follows = False
        if candidate is not None:
            tracker, run, last_raw = candidate
            advance, lead = tracker.advance(counter, received_at)
            if advance == 0:
                return False  # a duplicate of the newest in the row: the row goes on after it
            reach = MAX_PLAUSIBLE_SPEED * advance * self.sample_period
            follows = advance > 0 and lead <= MAX_COUNTER_LEAD
            follows = follows and abs(wrapped(position_raw - last_raw)) <= reach
        if candidate is None or not follows:
            tracker, run = SampleTracker(COUNTER_MODULO, self.sample_period), 0
        tracker.accept(counter, received_at)
        if run + 1 < RESTART_SAMPLES:
            self._restart = (tracker, run + 1, position_raw)
            return False
        self._restart = None
        self.counter_restarts += 1
        if self._state is Lifecycle.ACTIVE:
            # under command: what the drive did meanwhile is unknown, and so is its state now
            self.last_error = "the drive's sample counter started again (the drive restarted)"
            self._warn(self.last_error)
            self._state = Lifecycle.FAULT
        return True

    def _on_feedback(self, signals: Signals, received_at: float) -> None:
        status = int(signals["Status"])
        position_raw = float(signals["Position"])
        counter = int(signals["Counter"])
        plausible = self._plausible(counter, position_raw, received_at)
        is_new, lost = self._tracker.accept(counter, received_at) if plausible else (False, 0)
        if is_new:
            self._restart = None  # the counter so far goes on: what was rejected was corrupted
        elif (not plausible or counter != self._tracker.last_raw) and self._restarted(
            counter, position_raw, received_at
        ):
            # a row of samples ahead of the counter so far (rejected) or behind it (older ones)
            is_new, lost = True, self._tracker.restart(counter, received_at)
        else:
            self._counts["repeated" if plausible else "rejected"] += 1
            return
        if self._position_unwrapped is None:
            self._position_unwrapped = position_raw
        else:
            step = wrapped(position_raw - self._last_position_raw)
            self._position_unwrapped += step
        self._last_position_raw = position_raw
        self._status = status
        assert self._tracker.extended is not None
        self._emit_sample(
            Feedback(
                sample_time=self._tracker.extended * self.sample_period,
                position=self._position_unwrapped,
                velocity=float(signals["Velocity"]),
                counter=self._tracker.extended,
                status=status,
                received_at=received_at,
                stamp=self.frame_stamp,
            )
        )
        self._counts["lost"] += lost
