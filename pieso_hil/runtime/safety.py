"""What keeps the motor safe: the feedback watchdog, state windows, the hard command bound.

The monitor decides; the service acts (command zero, deactivate, report). Faults latch: once one
is raised the run ends, whatever follows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = ["Fault", "SafetyMonitor", "SafetySettings"]


@dataclass(frozen=True)
class Fault:
    """Why a run stopped: a short ``code`` and the reading that caused it."""

    code: str  # stale_feedback, drive_fault, position_window, velocity_limit, non_finite, send_failed, ...
    message: str
    t: float  # s since the loop started
    bits: int | None = None  # the drive's fault bits, for drive_fault
    ticks_since_new_sample: int | None = None  # for stale_feedback

    def as_dict(self) -> dict[str, object]:
        document: dict[str, object] = {
            "code": self.code,
            "message": self.message,
            "t_s": round(self.t, 6),
            "bits": self.bits,
        }
        if self.ticks_since_new_sample is not None:
            document["ticks_since_new_sample"] = self.ticks_since_new_sample
        return document


@dataclass(frozen=True)
class SafetySettings:
    max_command: float  # hard bound on |u|, the drive's input unit
    feedback_timeout_ticks: int  # this many ticks in a row without a new sample: fault
    loop_period_s: float  # s, the loop's tick period
    position_window: tuple[float, float] | None = None  # rad
    max_velocity: float | None = None  # rad/s
    max_send_failures: int = 3  # consecutive failed sends: fault


@dataclass
class SafetyMonitor:
    settings: SafetySettings
    fault: Fault | None = None
    clamped: int = 0  # commands cut to the bound
    non_finite_commands: int = 0
    send_failures: int = 0  # consecutive
    send_failures_total: int = 0
    history: list[Fault] = field(default_factory=list)

    def _raise(self, fault: Fault) -> Fault:
        if self.fault is None:
            self.fault = fault
        self.history.append(fault)
        return self.fault

    def check_feedback(
        self, t: float, now: float, newest_received_at: float | None, ticks_since_new_sample: int
    ) -> Fault | None:
        """Stale feedback: ``feedback_timeout_ticks`` (N) ticks in a row looked and found no new
        sample, and the newest sample is at least N - 1 tick periods old.

        Ticks, not an age alone: N ticks tolerate N - 1 samples lost in a row whatever the phase
        between the drive's clock and the loop's (an age threshold trips after N - 1 ticks when the
        sample's arrival falls late in a period). Only ticks the loop ran count, and the age must
        agree: deadlines skipped in a stall, or catch-up ticks run back to back after one, looked
        at the bus within one moment, which is no evidence that the drive went quiet (its frames
        wait in the bus queue, or, for an emulator sharing the host, it stalled too). A stall that
        outlasts the drive's own command watchdog is a drive fault, seen in its heartbeat.
        ``now`` and ``newest_received_at``: host monotonic s.
        """
        if newest_received_at is None:
            return None
        limit = self.settings.feedback_timeout_ticks
        age = now - newest_received_at
        if ticks_since_new_sample >= limit and age >= (limit - 1) * self.settings.loop_period_s:
            message = f"no new feedback for {ticks_since_new_sample} ticks ({age * 1e3:.0f} ms; timeout {limit} ticks)"
            return self._raise(
                Fault("stale_feedback", message, t, ticks_since_new_sample=ticks_since_new_sample)
            )
        return None

    def check_state(self, t: float, position: float, velocity: float) -> Fault | None:
        s = self.settings
        if not (math.isfinite(position) and math.isfinite(velocity)):
            return self._raise(
                Fault(
                    "non_finite",
                    f"non-finite feedback (position {position}, velocity {velocity})",
                    t,
                )
            )
        if (
            s.position_window is not None
            and not s.position_window[0] <= position <= s.position_window[1]
        ):
            low, high = s.position_window
            return self._raise(
                Fault(
                    "position_window",
                    f"position {position:.4g} rad left the window [{low:g}, {high:g}] rad",
                    t,
                )
            )
        if s.max_velocity is not None and abs(velocity) > s.max_velocity:
            return self._raise(
                Fault(
                    "velocity_limit",
                    f"|velocity| {abs(velocity):.4g} rad/s above {s.max_velocity:g} rad/s",
                    t,
                )
            )
        return None

    def check_drive(self, t: float, fault_bits: int | None) -> Fault | None:
        if fault_bits:
            return self._raise(
                Fault(
                    "drive_fault",
                    f"the drive reports fault bits 0x{fault_bits:x}",
                    t,
                    bits=fault_bits,
                )
            )
        return None

    def clamp(self, u: float) -> float:
        """The command within the hard bound; a non-finite one becomes 0 and is counted."""
        if not math.isfinite(u):
            self.non_finite_commands += 1
            return 0.0
        bound = self.settings.max_command
        if abs(u) > bound:
            self.clamped += 1
            return math.copysign(bound, u)
        return u

    def sent(self, ok: bool, t: float, reason: str = "") -> Fault | None:
        if ok:
            self.send_failures = 0
            return None
        self.send_failures += 1
        self.send_failures_total += 1
        if self.send_failures >= self.settings.max_send_failures:
            return self._raise(
                Fault("send_failed", f"{self.send_failures} sends in a row failed ({reason})", t)
            )
        return None

    def report(self, t: float, code: str, message: str) -> Fault:
        return self._raise(Fault(code, message, t))
