"""A drive's frames on its bus: sent and received, stamped, tapped for ``can.log``, and accounted.

:class:`FrameLink` is the half of :class:`~drivers.base.Drive` that moves and counts frames: what
one ``read()`` found (:class:`ReadResult`: new, lost, repeated and rejected samples, the newest
:class:`Feedback`), the send and receive counters, the bus stamps a replay computes the same
latencies from, and the decoding plumbing a replay uses (``ingest``, ``owns``, ``input_value``).
The protocol says how its frames read (``_handle``, ``_drive_enabled``, ``_drive_fault_bits``,
``_status_enabled``); the lifecycle is :class:`~drivers.base.Drive`'s.
"""

from __future__ import annotations

import struct
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from drivers.errors import BusError

__all__ = [
    "MAX_FRAMES_PER_READ",
    "Feedback",
    "FrameLink",
    "ReadResult",
    "clock_pair",
    "host_time",
]

#: Upper bound on frames one ``read()`` drains, so a flooding bus cannot stall the caller's tick.
MAX_FRAMES_PER_READ = 2000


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


class FrameLink(ABC):
    """One drive's frames: send and receive on ``_bus``, tap and stamp them, account the samples.

    ``bus_config`` is only read for the channel a tapped frame names when the frame has none.
    """

    #: (message, signal) of the host's input command in the protocol's DBC
    INPUT_SIGNAL: tuple[str, str] = ("", "")

    def __init__(self, bus_config: Mapping[str, Any] | None) -> None:
        self._bus_config = bus_config
        self._bus: can.BusABC | None = None
        self._newest: Feedback | None = None
        self._new_samples: list[Feedback] = []
        #: called with every frame received or sent, in that order (recording; must not block)
        self.frame_tap: Callable[[can.Message], None] | None = None
        #: the bus timestamp of the frame being handled, and of the newest frame sent (s, to the
        #: microsecond, as can.log keeps them: a replay computes the same latencies)
        self.frame_stamp: float | None = None
        self.sent_stamp: float | None = None
        self._counts = {"new": 0, "lost": 0, "repeated": 0, "rejected": 0}
        self.last_error: str | None = None
        self.frames_sent = 0  # every frame this drive put on the bus
        self.last_sent_stamp = 0.0
        self.send_failures = 0
        #: frames the tap raised on (not recorded), and its newest error
        self.tap_failures = 0
        self.last_tap_error: str | None = None

    # --- what the protocol reads from its frames ------------------------------------------------
    @abstractmethod
    def _handle(self, message: can.Message, received_at: float) -> None:
        """Account one received frame."""

    @abstractmethod
    def _drive_enabled(self) -> bool:
        """True once the drive itself reports it is enabled without fault."""

    @abstractmethod
    def _drive_fault_bits(self) -> int | None:
        """Latest fault bits reported by the drive, None before the first report."""

    @abstractmethod
    def _status_enabled(self, status: int) -> bool:
        """The protocol's reading of a sample's status bits: enabled and not faulted."""

    def _on_receive_failed(self) -> None:  # noqa: B027 - the lifecycle's hook, empty here
        """The bus failed to receive (``last_error`` says how); the lifecycle reacts."""

    # --- accounting -------------------------------------------------------------------------------
    def _emit_sample(self, sample: Feedback) -> None:
        """Account ``sample`` as the newest new one."""
        self._newest = sample
        self._new_samples.append(sample)
        self._counts["new"] += 1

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

    def take_samples(self) -> list[Feedback]:
        """The new samples accounted since the last call (replay), oldest first."""
        samples, self._new_samples = self._new_samples, []
        return samples

    def enabled_sample(self, sample: Feedback) -> bool:
        """Whether the drive reported itself enabled (and not faulted) in this sample."""
        return self._status_enabled(sample.status)

    # --- frames out -------------------------------------------------------------------------------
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
            self._tap(
                can.Message(
                    timestamp=self.last_sent_stamp,
                    arbitration_id=frame.arbitration_id,
                    is_extended_id=frame.is_extended_id,
                    is_rx=False,
                    is_remote_frame=frame.is_remote_frame,  # a request is logged as one (#R)
                    dlc=frame.dlc,
                    data=frame.data,
                    channel=frame.channel
                    if frame.channel is not None
                    else (self._bus_config or {}).get("channel"),
                )
            )

    def _tap(self, message: can.Message) -> None:
        """Hand ``message`` to :attr:`frame_tap`; a tap that raises loses it from the recording only.

        The frame was sent (or is handled next) whatever the recorder does: its error must not
        read as a failed send, nor stop a deactivate between its zero and its disable.
        """
        assert self.frame_tap is not None
        try:
            self.frame_tap(message)
        except Exception as error:
            self.tap_failures += 1
            self.last_tap_error = f"{type(error).__name__}: {error}"

    # --- frames in --------------------------------------------------------------------------------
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
            self._on_receive_failed()
            raise BusError(self.last_error) from error
        if message is None:
            return False
        if self.frame_tap is not None:
            message.is_rx = (
                True  # socketcan marks frames of other local processes as sent (MSG_DONTROUTE)
            )
            self._tap(message)
        self.frame_stamp = _stamp(message)
        self._handle(message, host_time(message, *clock_pair()))
        return True

    def _drain(self) -> None:
        """Receive until the queue is empty (bounded by MAX_FRAMES_PER_READ)."""
        for _ in range(MAX_FRAMES_PER_READ):
            if not self._receive_one(0.0):
                return

    # --- a recorded log's frames (replay) ---------------------------------------------------------
    def ingest(self, message: can.Message, received_at: float) -> None:
        """Account one frame that did not come from this drive's bus (replay of a recorded log)."""
        self.frame_stamp = _stamp(message)
        self._handle(message, received_at)

    def owns(self, message: can.Message) -> bool:
        """Whether ``message`` is a frame of this drive's node (either direction)."""
        codec = getattr(self, "codec", None)
        return codec is not None and bool(codec.owns(message))

    @classmethod
    def codec_for(cls, node_id: int) -> Any:
        """The frame codec of node ``node_id`` (its ``owns`` says which frames are the node's)."""
        raise NotImplementedError

    @classmethod
    def frame_ids(cls, node_id: int) -> frozenset[tuple[int, bool]]:
        """(arbitration id, extended) of node ``node_id``'s frames, both directions."""
        return frozenset(cls.codec_for(node_id).ids)

    @classmethod
    def received_ids(cls, node_id: int) -> frozenset[tuple[int, bool]]:
        """Those of :meth:`frame_ids` the host receives: the DBC's messages not sent by ``Host``
        (a bus's acceptance filters must pass them)."""
        codec = cls.codec_for(node_id)
        sent = {
            (codec.frame_id(message.name), message.is_extended_frame)
            for message in codec.database.messages
            if message.senders == ["Host"]
        }
        return cls.frame_ids(node_id) - sent

    def input_value(self, message: can.Message) -> float | None:
        """The input this drive was commanded by ``message`` (a recorded host frame), else None."""
        codec = getattr(self, "codec", None)
        name, signal = self.INPUT_SIGNAL
        if codec is None or codec.name_of(message) != name:
            return None
        _, signals = codec.decode(message, check_ranges=False)
        return float(signals[signal])

    def wire_value(self, u: float) -> float:
        """``u`` as the protocol carries it (float32 on both protocols): what the drive applies."""
        return float(struct.unpack("<f", struct.pack("<f", u))[0])

    def wire_within(self, u: float, bound: float) -> float:
        """``u`` (``|u| <= bound``) as the wire carries it (:meth:`wire_value`), or where that
        rounding would carry more than ``bound`` (float32 rounds 0.05 up to 0.0500000007), the wire
        value next to it toward zero: no drive reads a command beyond the bound."""
        wire = self.wire_value(u)
        return wire if abs(wire) <= bound else self._wire_step_toward_zero(wire)

    def _wire_step_toward_zero(self, wire: float) -> float:
        """The wire value next to ``wire`` (not 0) toward zero: float32's, one unit in the last
        place less in magnitude (its bits are sign and magnitude)."""
        bits = struct.unpack("<I", struct.pack("<f", wire))[0]
        return float(struct.unpack("<f", struct.pack("<I", bits - 1))[0])


def _stamp(message: can.Message) -> float | None:
    stamp = float(message.timestamp or 0.0)
    return round(stamp, 6) if stamp > 0 else None
