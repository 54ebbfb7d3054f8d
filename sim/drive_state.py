"""The emulated drive's state machine, shared by every personality, and what it counts.

DISABLED -> ENABLED on request, ``timing.enable_delay`` s later (a drive's start-up); any latched
fault (watchdog, invalid command, amplifier fault) zeroes the input and disables until cleared.
Its own watchdog latches ``timing.watchdog_timeout`` s after the last command while enabled. Time
is the emulator's clock (``clock``); the personality hears of every latch (``on_latch``: CiA 402
enters FAULT and sends its EMCY). :class:`EmulatorStats` is what the drive saw and did.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.pme1r import PME1RFault
from sim.faults import FaultCounts, FaultInjector

if TYPE_CHECKING:
    from sim.config import EmulatorConfig
    from sim.personalities.base import Personality

__all__ = ["DriveStateMachine", "EmulatorStats"]

#: the emulator's logger: pieso-sim names it in every line, and these lines are the emulator's
logger = logging.getLogger("sim.emulator")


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


class DriveStateMachine:
    """Enable, disable, latched faults, the watchdog and the commands of one emulated drive."""

    def __init__(
        self,
        config: EmulatorConfig,
        faults: FaultInjector,
        personality: Personality,
        clock: Callable[[], float],
    ) -> None:
        self.config = config
        self.faults = faults
        self._personality = personality
        self._clock = clock
        self.stats = EmulatorStats()
        self.command = 0.0  # the input the host asked for (applied only while enabled)
        self.enable_at: float | None = None  # an enable request pending (timing.enable_delay), s

    # --- deadlines ------------------------------------------------------------------------------
    def next_deadline(self) -> float:
        """When the drive next acts on its own (watchdog while enabled, a pending enable), s."""
        due = self.watchdog_deadline() if self.stats.enabled else math.inf
        return due if self.enable_at is None else min(due, self.enable_at)

    def watchdog_deadline(self) -> float:
        last = self.stats.last_command_at
        return (self._clock() if last is None else last) + self.config.timing.watchdog_timeout

    def on_deadlines(self, now: float) -> None:
        """What is due at ``now``: the drive_fault knob's latch, the watchdog, a pending enable."""
        if self.faults.active("drive_fault", now):
            self.latch(PME1RFault.AMPLIFIER_FAULT)
        if self.stats.enabled and now >= self.watchdog_deadline():
            self.stats.watchdog_trips += 1
            self.stats.watchdog_tripped_at = now
            self.latch(PME1RFault.WATCHDOG_EXPIRED)
        if self.enable_at is not None and now >= self.enable_at:
            self.enable_at = None
            self._enable_now()

    # --- transitions ----------------------------------------------------------------------------
    def latch(self, fault: int) -> None:
        """Latch ``fault``: the input zeroed, the drive disabled until the faults are cleared."""
        self.stats.faults |= int(fault)
        self.stats.enabled = False
        self.enable_at = None
        self.stats.applied_input = 0.0
        self._personality.on_latch(int(fault))

    def enable(self) -> None:
        """An enable request: in effect ``timing.enable_delay`` s later (a drive's start-up)."""
        delay = self.config.timing.enable_delay
        if delay > 0 and not self.stats.enabled:
            if self.enable_at is None:  # a repeated request does not restart the drive's start-up
                self.enable_at = self._clock() + delay
            return
        self._enable_now()

    def _enable_now(self) -> None:
        now = self._clock()
        if self.stats.faults or self.faults.active("drive_fault", now):
            return  # a drive with latched faults refuses to enable
        self.stats.enabled = True
        self.stats.enabled_at = now
        self.stats.last_command_at = now  # the watchdog's grace starts at enable
        self.command = 0.0
        self.stats.applied_input = 0.0

    def disable(self) -> None:
        self.stats.enabled = False
        self.enable_at = None
        self.stats.applied_input = 0.0

    def clear_faults(self) -> None:
        """Clear the latched faults; the drive_fault knob's cause, while on, latches again."""
        self.stats.faults = (
            PME1RFault.AMPLIFIER_FAULT if self.faults.active("drive_fault", self._clock()) else 0
        )

    def on_command(self, value: float, input_allowed: bool = True) -> None:
        """A command of ``value`` (V or Nm): counted, flagged (and latched) beyond the plant's
        limit, applied while enabled and ``input_allowed`` (the personality's mode allows it)."""
        stats = self.stats
        now = self._clock()
        stats.commands_received += 1
        stats.last_command = value
        if math.isfinite(value):
            stats.max_abs_command = max(stats.max_abs_command, abs(value))
        if stats.enabled and stats.last_command_at is not None:
            stats.max_command_gap = max(stats.max_command_gap, now - stats.last_command_at)
        unit = self._personality.input_unit
        limit = self.config.plant.voltage_limit if unit == "V" else self.config.plant.torque_limit
        if not math.isfinite(value) or abs(value) > limit:
            stats.commands_flagged += 1
            logger.warning("flagged command %r (limit +-%g %s)", value, limit, unit)
            if stats.enabled:
                self.latch(PME1RFault.COMMAND_INVALID)
            return
        if not stats.enabled or not input_allowed:
            stats.commands_ignored += 1
            return
        stats.last_command_at = now
        self.command = value
        stats.applied_input = value
