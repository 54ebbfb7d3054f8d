"""The drive interface every protocol module implements, and its ros2_control-like lifecycle.

``UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE --deactivate--> INACTIVE --close--> CLOSED``.
A drive that reports a fault (or a receive that fails) while ACTIVE moves it to ``FAULT``: commands
are refused there and ``deactivate()`` brings it back to ``INACTIVE``. A failed send raises
:class:`BusError` and leaves the drive ACTIVE: the caller counts and decides. Units: rad, rad/s, s, and the
protocol's input unit (``V`` or ``Nm``).
"""

from __future__ import annotations

import enum
import logging
import math
import struct
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import can

from drivers.bus import open_bus
from drivers.errors import BusError, CommandRefused, DriveError

__all__ = [
    "ACTIVATE_TIMEOUT_S",
    "Drive",
    "Feedback",
    "Lifecycle",
    "ReadResult",
    "clock_pair",
    "host_time",
]

logger = logging.getLogger(__name__)

#: Upper bound on frames one ``read()`` drains, so a flooding bus cannot stall the caller's tick.
MAX_FRAMES_PER_READ = 2000
#: s a drive gets to confirm an enable by default (a run config's ``drive.activate_timeout_s``)
ACTIVATE_TIMEOUT_S = 1.0


class Lifecycle(enum.Enum):
    """ros2_control-like lifecycle states of a :class:`Drive`."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    CLOSED = "closed"


@dataclass(frozen=True)
class Feedback:
    """One measured sample of the motor shaft.

    ``sample_time`` (s) is on the drive's clock, derived from its sample counter (protocols without a
    counter use ``received_at``); ``received_at`` is host ``time.monotonic()`` s at reception.
    """

    sample_time: float
    position: float  # rad
    velocity: float  # rad/s
    counter: int  # extended (unwrapped) sample counter
    status: int  # protocol status bits
    received_at: float  # s, host monotonic
    #: the input the drive applied over the interval this sample ends: as it reports it, after
    #: its own limiting (ODrive 0.6's Get_Torques), or as the host sent it for that cycle (CiA 402:
    #: the target before the previous SYNC); None where the protocol tells neither
    applied_input: float | None = None
    #: s, the frame's bus timestamp as a log keeps it (to the microsecond; None if it had none)
    stamp: float | None = None


@dataclass(frozen=True)
class ReadResult:
    """What one non-blocking ``read()`` found on the bus since the previous one."""

    feedback: Feedback | None  # the newest sample, None if none arrived
    new_samples: int = 0
    lost_samples: int = 0  # counter gaps
    repeated_samples: int = 0  # stale, duplicate or out-of-order counters
    rejected_frames: int = 0  # undecodable, non-finite or out-of-range frames for this drive
    drive_fault: int | None = (
        None  # fault bits of the newest heartbeat so far; None before the first
    )
    samples: tuple[Feedback, ...] = ()  # every new sample since the previous read, oldest first


def clock_pair() -> tuple[float, float]:
    """(monotonic, wall-clock) s of one instant, for :func:`host_time`.

    The wall clock is read between two monotonic reads: a preemption between separate reads would
    shift every stamp mapped with the pair by its length (ms under load). The tightest of at most
    three tries is kept, with the midpoint of its bracket.
    """
    best: tuple[float, float, float] | None = None
    for _ in range(3):
        before = time.monotonic()
        wall = time.time()
        after = time.monotonic()
        if best is None or after - before < best[0]:
            best = (after - before, (before + after) / 2, wall)
        if after - before < 1e-4:
            break
    assert best is not None
    return best[1], best[2]


def host_time(message: can.Message, now_monotonic: float, now_wall: float) -> float:
    """A frame's reception time on the host's monotonic clock.

    python-can stamps frames with wall-clock seconds (the kernel's stamp on socketcan); this keeps
    that precision on the monotonic clock. Stamps that are missing or implausible (more than 5 s
    from now) fall back to the time of draining.
    """
    age = now_wall - float(message.timestamp or 0.0)
    if 0.0 <= age <= 5.0:
        return now_monotonic - age
    return now_monotonic


class Drive(ABC):
    """A motor drive on a CAN bus with a lifecycle; subclasses implement one protocol.

    ``bus_config`` holds python-can arguments for :func:`drivers.bus.open_bus` (the drive opens and
    closes that bus); or pass an open ``bus`` (shared: the drive never shuts it down). Subclasses
    provide the protocol hooks (``_enable_frames``, ``_disable_frames``, ``_input_frame``, ``_handle``,
    ``_drive_enabled``, ``_drive_fault_bits``); this class owns the state machine, the refusal rules,
    the never-raising ``deactivate`` and the read accounting.

    Each protocol class states its facts once, as class attributes; :mod:`drivers.protocols` lists
    the classes, and the config, the emulator, the rig and the service look the facts up there.
    """

    #: the protocol's name in configs (``drive.protocol``)
    PROTOCOL: ClassVar[str]
    #: the unit of the input ``u``: ``"V"`` or ``"Nm"``
    INPUT_UNIT: ClassVar[str]
    #: the largest |u| the drive's protocol accepts, in :attr:`INPUT_UNIT`
    INPUT_RANGE: ClassVar[float]
    #: node ids run ``0..HIGHEST_NODE_ID``
    HIGHEST_NODE_ID: ClassVar[int]
    #: the frame layouts (cantools DBC)
    DBC_PATH: ClassVar[Path]

    def __init__(
        self,
        bus_config: Mapping[str, Any] | None,
        bus: can.BusABC | None,
        *,
        input_limit: float,
        sample_period: float,
        activate_timeout: float,
    ) -> None:
        if (bus_config is None) == (bus is None):
            raise DriveError(
                "bus: give exactly one of bus_config (the drive opens and closes it) or an open bus"
            )
        if not (math.isfinite(input_limit) and 0 < input_limit <= self.INPUT_RANGE):
            raise DriveError(
                f"input_limit: must be in (0, {self.INPUT_RANGE:g}] {self.INPUT_UNIT} (the {self.PROTOCOL} "
                f"drive's range), got {input_limit!r}"
            )
        if not (math.isfinite(sample_period) and sample_period > 0):
            raise DriveError(f"sample_period: must be > 0 s, got {sample_period!r}")
        if not (math.isfinite(activate_timeout) and activate_timeout > 0):
            raise DriveError(
                f"activate_timeout: must be finite and > 0 s, got {activate_timeout!r}"
            )
        self._input_limit = float(input_limit)
        self._sample_period = float(sample_period)
        self._activate_timeout = float(activate_timeout)
        self._state = Lifecycle.UNCONFIGURED
        self._bus_config = bus_config
        self._shared_bus = bus
        self._bus: can.BusABC | None = None
        self._newest: Feedback | None = None
        self._new_samples: list[Feedback] = []
        #: called with every frame received or sent, in that order (recording; must not block)
        self.frame_tap: Callable[[can.Message], None] | None = None
        #: the bus timestamp of the frame being handled, and of the newest frame sent (s, to the
        #: microsecond, as can.log keeps them: a replay computes the same latencies)
        self.frame_stamp: float | None = None
        self.sent_stamp: float | None = None
        self._heartbeat: dict[str, float | int] | None = None
        self._counts = {"new": 0, "lost": 0, "repeated": 0, "rejected": 0}
        self.last_error: str | None = None
        self.last_command: float | None = None
        self.frames_sent = 0  # every frame this drive put on the bus
        self.last_sent_stamp = 0.0
        self.send_failures = 0

    # --- properties ---------------------------------------------------------------------------
    @property
    def input_unit(self) -> str:
        """``"V"`` or ``"Nm"``."""
        return self.INPUT_UNIT

    @property
    def input_limit(self) -> float:
        """Largest |command| accepted, in :attr:`input_unit`."""
        return self._input_limit

    @property
    def sample_period(self) -> float:
        """The drive's feedback period, s."""
        return self._sample_period

    @property
    def state(self) -> Lifecycle:
        return self._state

    @property
    def heartbeat(self) -> dict[str, float | int] | None:
        """The newest decoded heartbeat signals (protocol names), None before the first."""
        return self._heartbeat

    def reported_identity(self) -> dict[str, Any]:
        """What the drive said about itself at configure (serial, firmware, identity object), in
        the protocol's names; empty where the protocol has no such frame (PME1R)."""
        return {}

    def describe_fault(self, bits: int) -> str:
        """Fault ``bits`` as the protocol names them (hex here; protocols name their bits)."""
        return f"0x{bits:x}"

    def clear_faults(self) -> None:
        """Ask the drive to clear its latched faults (only while INACTIVE: a deliberate operator act)."""
        if self._state is not Lifecycle.INACTIVE:
            raise DriveError(f"clear_faults: only while INACTIVE, drive is {self._state.name}")
        self._send(self._clear_faults_frame())
        self._heartbeat = None  # the next heartbeat tells whether the clear took

    @abstractmethod
    def _clear_faults_frame(self) -> can.Message:
        """The frame that clears the drive's latched faults."""

    # --- protocol hooks -----------------------------------------------------------------------
    def _open(self) -> can.BusABC:
        return (
            self._shared_bus if self._shared_bus is not None else open_bus(self._bus_config or {})
        )

    #: True where the enable sequence itself resets a latched fault (CiA 402's fault reset is a
    #: transition of the state machine it walks); otherwise a latched fault refuses ``activate``
    RESETS_LATCHED_FAULTS: bool = False

    def _setup(self) -> None:  # noqa: B027 - a hook most protocols leave empty
        """Protocol setup at configure, after the bus opened (SDO, PDO mapping); nothing moves."""

    def _send_input(self, u: float) -> None:
        """Put input ``u`` on the bus (a protocol whose input needs more than one frame extends this)."""
        self._send(self._input_frame(u))

    def _release(self, bus: can.BusABC) -> None:
        if self._shared_bus is None:
            bus.shutdown()

    @abstractmethod
    def _enable_frames(self) -> list[can.Message]:
        """Frames that enable the drive with a zero input."""

    @abstractmethod
    def _disable_frames(self) -> list[can.Message]:
        """Frames that zero the input and disable the drive, in that order."""

    @abstractmethod
    def _input_frame(self, u: float) -> can.Message:
        """The frame that commands input ``u``."""

    @abstractmethod
    def _drive_enabled(self) -> bool:
        """True once the drive itself reports it is enabled without fault."""

    @abstractmethod
    def _drive_fault_bits(self) -> int | None:
        """Latest fault bits reported by the drive, None before the first report."""

    def _take_result(self) -> ReadResult:
        """The accounting since the previous ``read()``, then reset."""
        counts = self._counts
        result = ReadResult(
            feedback=self._newest if counts["new"] else None,
            samples=tuple(self._new_samples),
            new_samples=counts["new"],
            lost_samples=counts["lost"],
            repeated_samples=counts["repeated"],
            rejected_frames=counts["rejected"],
            drive_fault=self._drive_fault_bits(),
        )
        self._counts = {key: 0 for key in counts}
        self._new_samples = []
        return result

    # --- lifecycle ----------------------------------------------------------------------------
    def configure(self) -> None:
        """Open the bus; feedback becomes readable, no motion is commanded."""
        if self._state is not Lifecycle.UNCONFIGURED:
            raise DriveError(f"configure: only from UNCONFIGURED, drive is {self._state.name}")
        self._bus = self._open()
        try:
            self._setup()
        except BaseException:  # the drive stays UNCONFIGURED: deactivate sends it nothing
            bus, self._bus = self._bus, None
            try:
                self._release(bus)
            except Exception as error:
                logger.warning("configure: releasing the bus: %s", error)
            raise
        self._state = Lifecycle.INACTIVE

    def activate(self, feed_others: Callable[[], None] | None = None) -> None:
        """Enable the drive and wait (bounded) until it reports enabled; commands are then allowed.

        Raises :class:`DriveError` (after disabling again) if the drive reports a fault or does not
        confirm within ``activate_timeout`` s. Latched drive faults are not cleared here: that is a
        deliberate ``clear_faults()`` by the operator. ``feed_others`` is called once a sample
        period while it waits: drives enabled before this one keep their watchdogs fed.
        """
        if self._state is not Lifecycle.INACTIVE:
            raise DriveError(f"activate: only from INACTIVE, drive is {self._state.name}")
        self._drain()
        fault = self._drive_fault_bits()
        if fault and not self.RESETS_LATCHED_FAULTS:
            described = self.describe_fault(fault)
            raise DriveError(f"activate: drive reports faults {described}; clear them first")
        if feed_others is not None:
            feed_others()
        for frame in self._enable_frames():
            self._send(frame)
        deadline = time.monotonic() + self._activate_timeout
        next_feed = time.monotonic() + self._sample_period
        while time.monotonic() < deadline:
            self._drain()
            fault = self._drive_fault_bits()
            if fault:
                break
            if self._drive_enabled():
                self.last_command = 0.0
                self._state = Lifecycle.ACTIVE
                return
            if time.monotonic() >= next_feed:  # keep the drive's watchdog fed while it enables
                self._send_input(0.0)
                if feed_others is not None:
                    feed_others()
                next_feed += self._sample_period
            self._wait_for_frame(min(next_feed, deadline) - time.monotonic())
        self._send_all(self._disable_frames())
        # the time-out is the run config's drive.activate_timeout_s: name it, so a slow drive (or a
        # slow machine) is one edit away from enabling
        reason = (
            f"drive reports faults {self.describe_fault(fault)}"
            if fault
            else f"no confirmation within {self._activate_timeout:g} s "
            "(activate_timeout; drive.activate_timeout_s in a run config)"
        )
        raise DriveError(f"activate: drive did not enable: {reason}")

    def deactivate(self) -> bool:
        """Send a zero input, then disable. Idempotent; never raises. True if every frame was sent."""
        if self._state in (Lifecycle.UNCONFIGURED, Lifecycle.CLOSED) or self._bus is None:
            return True
        ok = self._send_all(self._disable_frames())
        self._state = Lifecycle.INACTIVE
        self.last_command = None
        return ok

    def __enter__(self) -> Drive:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Deactivate if needed and release the bus. Idempotent; never raises."""
        if self._state is Lifecycle.CLOSED:
            return
        if self._state in (Lifecycle.ACTIVE, Lifecycle.FAULT):
            self.deactivate()
        if self._bus is not None:
            try:
                self._release(self._bus)
            except Exception as error:
                self.last_error = f"close: {type(error).__name__}: {error}"
                logger.warning("%s", self.last_error)
        self._bus = None
        self._state = Lifecycle.CLOSED

    # --- loop API -----------------------------------------------------------------------------
    def read(self) -> ReadResult:
        """Drain everything queued on the bus (non-blocking) and return the accounting."""
        if self._state in (Lifecycle.UNCONFIGURED, Lifecycle.CLOSED):
            raise DriveError(f"read: drive is {self._state.name}")
        self._drain()
        self._check_drive_health()
        return self._take_result()

    def command(self, u: float) -> None:
        """Command input ``u`` (:attr:`input_unit`). Raises :class:`CommandRefused`, sending nothing,
        unless ACTIVE, finite and within ``input_limit``."""
        if self._state is not Lifecycle.ACTIVE:
            raise CommandRefused(f"command refused: drive is {self._state.name}, not ACTIVE")
        try:
            value = float(u)
        except (TypeError, ValueError):
            raise CommandRefused(f"command refused: not a number: {u!r}") from None
        if not math.isfinite(value):
            raise CommandRefused(f"command refused: non-finite value {value!r}")
        if abs(value) > self._input_limit:
            raise CommandRefused(
                f"command refused: {value!r} {self.input_unit} beyond the limit +-{self._input_limit} {self.input_unit}"
            )
        self._send_input(value)
        self.last_command = value

    # --- helpers ------------------------------------------------------------------------------
    def _check_drive_health(self) -> None:
        if self._state is Lifecycle.ACTIVE and (
            self._drive_fault_bits() or not self._drive_enabled()
        ):
            fault = self._drive_fault_bits() or 0
            self.last_error = f"drive left enabled state (faults {self.describe_fault(fault)})"
            logger.warning("%s", self.last_error)
            self._state = Lifecycle.FAULT

    def _send(self, frame: can.Message) -> None:
        assert self._bus is not None
        stamp = time.time()  # before it leaves: no answer to the frame can be stamped earlier
        try:
            self._bus.send(frame)
        except Exception as error:
            # the drive stays ACTIVE: the caller counts failed sends and decides (safety.max_send_failures);
            # meanwhile the drive holds its last input and its own watchdog bounds how long
            self.last_error = f"send 0x{frame.arbitration_id:x}: {type(error).__name__}: {error}"
            self.send_failures += 1
            raise BusError(self.last_error) from error
        self.frames_sent += 1
        self.last_sent_stamp = stamp  # wall-clock s, as the tap records it
        self.sent_stamp = round(stamp, 6)  # as can.log keeps it
        if self.frame_tap is not None:
            self.frame_tap(
                can.Message(
                    timestamp=self.last_sent_stamp,
                    arbitration_id=frame.arbitration_id,
                    is_extended_id=frame.is_extended_id,
                    is_rx=False,
                    dlc=frame.dlc,
                    data=frame.data,
                    channel=frame.channel
                    if frame.channel is not None
                    else (self._bus_config or {}).get("channel"),
                )
            )

    def _send_all(self, frames: list[can.Message]) -> bool:
        ok = True
        for frame in frames:
            try:
                self._send(frame)
            except BusError:
                logger.warning("%s", self.last_error)
                ok = False
        return ok

    def _wait_for_frame(self, timeout: float) -> None:
        """Block up to ``timeout`` s for the next frame and account it (used only while activating)."""
        if timeout <= 0 or self._bus is None:
            return
        self._receive_one(timeout)

    def _receive_one(self, timeout: float) -> bool:
        """Receive one frame (waiting up to ``timeout`` s) and hand it to the protocol; False if none."""
        assert self._bus is not None
        try:
            message = self._bus.recv(timeout)
        except Exception as error:
            self.last_error = f"receive: {type(error).__name__}: {error}"
            if self._state is Lifecycle.ACTIVE:
                self._state = Lifecycle.FAULT
            raise BusError(self.last_error) from error
        if message is None:
            return False
        if self.frame_tap is not None:
            message.is_rx = (
                True  # socketcan marks frames of other local processes as sent (MSG_DONTROUTE)
            )
            self.frame_tap(message)
        self.frame_stamp = _stamp(message)
        self._handle(message, host_time(message, *clock_pair()))
        return True

    def ingest(self, message: can.Message, received_at: float) -> None:
        """Account one frame that did not come from this drive's bus (replay of a recorded log)."""
        self.frame_stamp = _stamp(message)
        self._handle(message, received_at)

    def take_samples(self) -> list[Feedback]:
        """The new samples accounted since the last call (replay), oldest first."""
        samples, self._new_samples = self._new_samples, []
        return samples

    def owns(self, message: can.Message) -> bool:
        """Whether ``message`` is a frame of this drive's node (either direction)."""
        codec = getattr(self, "codec", None)
        return codec is not None and bool(codec.owns(message))

    #: (message, signal) of the host's input command in the protocol's DBC
    INPUT_SIGNAL: tuple[str, str] = ("", "")

    @classmethod
    def codec_for(cls, node_id: int) -> Any:
        """The frame codec of node ``node_id`` (its ``owns`` says which frames are the node's)."""
        raise NotImplementedError

    @classmethod
    def frame_ids(cls, node_id: int) -> frozenset[tuple[int, bool]]:
        """(arbitration id, extended) of node ``node_id``'s frames, both directions."""
        return frozenset(cls.codec_for(node_id).ids)

    @classmethod
    def options_for(cls, config: Any) -> dict[str, Any]:
        """Protocol-specific constructor arguments from a run config (none by default)."""
        return {}

    def input_value(self, message: can.Message) -> float | None:
        """The input this drive was commanded by ``message`` (a recorded host frame), else None."""
        codec = getattr(self, "codec", None)
        name, signal = self.INPUT_SIGNAL
        if codec is None or codec.name_of(message) != name:
            return None
        _, signals = codec.decode(message, check_ranges=False)
        return float(signals[signal])

    def enabled_sample(self, sample: Feedback) -> bool:
        """Whether the drive reported itself enabled (and not faulted) in this sample."""
        return self._status_enabled(sample.status)

    @abstractmethod
    def _status_enabled(self, status: int) -> bool:
        """The protocol's reading of a sample's status bits: enabled and not faulted."""

    def wire_value(self, u: float) -> float:
        """``u`` as the protocol carries it (float32 on both protocols): what the drive applies."""
        return float(struct.unpack("<f", struct.pack("<f", u))[0])

    def _drain(self) -> None:
        """Receive until the queue is empty (bounded by MAX_FRAMES_PER_READ)."""
        for _ in range(MAX_FRAMES_PER_READ):
            if not self._receive_one(0.0):
                return

    @abstractmethod
    def _handle(self, message: can.Message, received_at: float) -> None:
        """Account one received frame."""


def _stamp(message: can.Message) -> float | None:
    stamp = float(message.timestamp or 0.0)
    return round(stamp, 6) if stamp > 0 else None


def require_node_id(node_id: int, highest: int, lowest: int = 0) -> int:
    """Validate a node id in ``lowest..highest``."""
    if (
        not isinstance(node_id, int)
        or isinstance(node_id, bool)
        or not lowest <= node_id <= highest
    ):
        raise DriveError(f"node_id: must be an integer in {lowest}..{highest}, got {node_id!r}")
    return node_id
