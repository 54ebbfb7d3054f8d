"""Fault injection on the emulator's outgoing frames: loss (with bursts), silence (once or repeated),
delay, duplication, reordering, corrupted payloads; plus the knobs the emulator itself acts on (frozen
values, a frozen counter, values outside the protocol's ranges, drive fault, exit). Seeded;
thread-safe knob changes; knows frames but not buses or clocks (times are given).
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from dataclasses import dataclass, field

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["KNOBS", "STATE_KNOBS", "FaultConfig", "FaultCounts", "FaultInjector"]


class FaultConfig(BaseModel):
    """Fault knobs at start-up (all off by default); each can be changed at run time."""

    model_config = ConfigDict(extra="forbid")

    loss_probability: float = Field(
        0.0, ge=0, le=1, description="probability a frame starts a loss burst"
    )
    loss_burst: int = Field(1, ge=1, le=1000, description="frames lost per loss event")
    silence_start: float | None = Field(
        None, ge=0, le=1e6, description="s after start: all output stops"
    )
    silence_duration: float = Field(0.0, ge=0, le=1e6, description="s of silence")
    silence_period: float | None = Field(
        None, gt=0, le=1e6, description="s: the silence repeats with this period (None: once)"
    )
    delay: float = Field(0.0, ge=0, le=10, description="s added to every outgoing frame")
    duplicate_probability: float = Field(0.0, ge=0, le=1)
    reorder_probability: float = Field(
        0.0, ge=0, le=1, description="a frame is held and sent after the next one"
    )
    corrupt_probability: float = Field(
        0.0, ge=0, le=1, description="payload replaced by 0..8 random bytes"
    )
    frozen: bool = Field(False, description="position and velocity stop changing (stuck sensor)")
    frozen_counter: bool = Field(
        False,
        description="the drive repeats its last feedback frame, counter included (hung firmware)",
    )
    invalid_probability: float = Field(
        0.0,
        ge=0,
        le=1,
        description="a feedback sample carries values outside the protocol's ranges (PME1R: velocity raw -32768, "
        "status bits 6-7; ODrive: NaN, infinite or out-of-range estimates)",
    )
    drive_fault: bool = Field(False, description="the amplifier reports a fault while this is on")
    onset: float | None = Field(
        None,
        ge=0,
        le=1e6,
        description="s after start: frozen, frozen_counter and drive_fault act from then (None: at once)",
    )
    exit_after: float | None = Field(
        None, ge=0, le=1e6, description="s after start: crash (no goodbye frames)"
    )
    exit_code: int = Field(3, ge=1, le=255, description="process exit status of the crash")
    seed: int = Field(0, ge=0, description="seed of every random fault decision")


#: Run-time knob names (the SimControl frame's Knob values map onto these, see sim/emulator_control.dbc).
KNOBS = (
    "loss_probability",
    "loss_burst",
    "silence",
    "delay",
    "duplicate_probability",
    "reorder_probability",
    "corrupt_probability",
    "frozen",
    "drive_fault",
    "exit",
    "clear",
    "frozen_counter",
    "invalid_probability",
)

#: The knobs the emulator itself acts on from ``onset`` (see :meth:`FaultInjector.active`).
STATE_KNOBS = ("frozen", "frozen_counter", "drive_fault")


@dataclass
class FaultCounts:
    """Frames the injector acted on."""

    dropped: int = 0
    silenced: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delayed: int = 0
    invalid: int = 0  # feedback samples sent with values outside the protocol's ranges


@dataclass(order=True)
class _Pending:
    due: float
    order: int
    frame: can.Message = field(compare=False)


class FaultInjector:
    """Decides what happens to each outgoing frame; ``process(frame, now)`` returns what to send now,
    ``release(now)`` the delayed frames that are due, ``next_due()`` when the next one is."""

    def __init__(self, config: FaultConfig | None = None, start_time: float = 0.0) -> None:
        self.config = config if config is not None else FaultConfig()
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(self.config.seed)
        self._burst_left = 0
        self.rebase(start_time)
        self._held: dict[int, can.Message] = {}
        self._pending: list[_Pending] = []
        self._order = itertools.count()
        self.counts = FaultCounts()
        self.exit_requested: int | None = None

    def rebase(self, start_time: float) -> None:
        """Set the time (s) that ``silence_start``, ``onset`` and ``exit_after`` count from."""
        with self._lock:
            self._start = start_time
            self._silent_from = self._silent_until = -1.0
            self._silence_period = self.config.silence_period
            if self.config.silence_start is not None:
                self._silent_from = start_time + self.config.silence_start
                self._silent_until = self._silent_from + self.config.silence_duration
            self._onset_at = (
                -math.inf if self.config.onset is None else start_time + self.config.onset
            )

    # --- knobs --------------------------------------------------------------------------------
    def set(self, knob: str, value: float, now: float) -> None:
        """Change knob ``knob`` (one of :data:`KNOBS`) at time ``now`` s; ``silence`` lasts ``value`` s."""
        with self._lock:
            if knob == "silence":
                self._silent_from, self._silent_until = now, now + max(0.0, value)
                self._silence_period = None
            elif knob == "exit":
                self.exit_requested = int(value) or self.config.exit_code
            elif knob == "clear":
                self.config = FaultConfig(seed=self.config.seed)
                self._silent_from = self._silent_until = -1.0
                self._silence_period = None
                self._burst_left = 0
            elif knob in STATE_KNOBS:
                self.config = self.config.model_copy(update={knob: bool(value)})
                self._onset_at = (
                    -math.inf
                )  # a change at run time acts at once (the config's onset with it)
            elif knob == "loss_burst":
                self.config = FaultConfig.model_validate(
                    self.config.model_dump() | {knob: int(value)}
                )
            elif knob in KNOBS:
                self.config = FaultConfig.model_validate(
                    self.config.model_dump() | {knob: float(value)}
                )
            else:
                raise ValueError(f"knob: one of {', '.join(KNOBS)}, got {knob!r}")

    @property
    def frozen(self) -> bool:
        """The knob as set (whether it acts yet: :meth:`active`)."""
        return self.config.frozen

    @property
    def drive_fault(self) -> bool:
        """The knob as set (whether it acts yet: :meth:`active`)."""
        return self.config.drive_fault

    def active(self, knob: str, now: float) -> bool:
        """Whether state knob ``knob`` (one of :data:`STATE_KNOBS`) is on and acts at ``now`` s."""
        with self._lock:
            return bool(getattr(self.config, knob)) and now >= self._onset_at

    def invalid_sample(self) -> int | None:
        """Which of 4 out-of-range variants the next feedback sample carries, None if valid (seeded)."""
        with self._lock:
            p = self.config.invalid_probability
            if p and self._rng.random() < p:
                self.counts.invalid += 1
                return int(self._rng.integers(0, 4))
            return None

    def exit_due(self, now: float) -> int | None:
        """The crash exit code once a crash is due at ``now``, else None."""
        if self.exit_requested is not None:
            return self.exit_requested
        if self.config.exit_after is not None and now >= self._start + self.config.exit_after:
            return self.config.exit_code
        return None

    # --- frames -------------------------------------------------------------------------------
    def process(self, frame: can.Message, now: float) -> list[can.Message]:
        """The frames to send now in place of ``frame`` (possibly none; delayed ones come from release)."""
        with self._lock:
            config, rng = self.config, self._rng
            if self._silent(now):
                self.counts.silenced += 1
                return []
            if self._burst_left > 0:
                self._burst_left -= 1
                self.counts.dropped += 1
                return []
            if config.loss_probability and rng.random() < config.loss_probability:
                self._burst_left = config.loss_burst - 1
                self.counts.dropped += 1
                return []
            if config.corrupt_probability and rng.random() < config.corrupt_probability:
                frame = self._corrupt(frame)
            out = [frame]
            if config.duplicate_probability and rng.random() < config.duplicate_probability:
                self.counts.duplicated += 1
                out.append(_copy(frame))
            key = frame.arbitration_id
            held = self._held.pop(key, None)
            if held is not None:
                out.append(held)  # the held frame goes out after its successor: reordered
            elif config.reorder_probability and rng.random() < config.reorder_probability:
                self.counts.reordered += 1
                self._held[key] = out.pop(0)
            if config.delay > 0:
                for item in out:
                    self.counts.delayed += 1
                    heapq.heappush(
                        self._pending, _Pending(now + config.delay, next(self._order), item)
                    )
                return []
            return out

    def _silent(self, now: float) -> bool:
        if self._silence_period is None or now < self._silent_from:
            return self._silent_from <= now < self._silent_until
        return (
            now - self._silent_from
        ) % self._silence_period < self._silent_until - self._silent_from

    def release(self, now: float) -> list[can.Message]:
        """Delayed frames due at or before ``now``, in due order."""
        with self._lock:
            out = []
            while self._pending and self._pending[0].due <= now:
                out.append(heapq.heappop(self._pending).frame)
            return out

    def next_due(self) -> float | None:
        """When the next delayed frame is due, s; None if none is pending."""
        with self._lock:
            return self._pending[0].due if self._pending else None

    def _corrupt(self, frame: can.Message) -> can.Message:
        self.counts.corrupted += 1
        length = int(self._rng.integers(0, 9))
        data = bytes(self._rng.integers(0, 256, size=length, dtype=np.uint8))
        return can.Message(
            arbitration_id=frame.arbitration_id,
            is_extended_id=frame.is_extended_id,
            data=data,
            dlc=length,
        )


def _copy(frame: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        data=bytes(frame.data),
        dlc=frame.dlc,
    )
