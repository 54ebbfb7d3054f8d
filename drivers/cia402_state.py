"""What the host reads of a CiA 402 drive's state machine, and the controlword it sends next.

From the newest statusword (0x6041), EMCY, heartbeat and NMT state: the controlword one transition
closer to OPERATION ENABLED, whether the drive is enabled, its fault code and the fault's one-line
text. Faults: the newest EMCY's error code, the statusword's fault bit (with the EMCY's code, or
0x1000 when none said which), heartbeat loss (0x8130, the CiA 301 code, after 2.5 producer periods
without one). An EMCY's error register and manufacturer bytes go with its code into the
fault's text. A fault reset in flight makes the statuswords sampled before it stale.
"""

from __future__ import annotations

import time

from canopen.emcy import EmcyError

from drivers.cia402_profile import FAULT_BIT, TOWARD_ENABLED, Cia402State, Controlword, cia402_state

__all__ = ["GENERIC_FAULT", "HEARTBEAT_LOST", "RESET_GRACE_PERIODS", "Cia402Status"]

#: the host's fault codes where the drive sent none (CiA 301 EMCY codes)
GENERIC_FAULT = 0x1000
HEARTBEAT_LOST = 0x8130
#: sample periods after a fault reset during which the statusword's fault bit is not yet its answer
RESET_GRACE_PERIODS = 10


class Cia402Status:
    """The host's view of one node's CiA 402 state (times on the host's monotonic clock, s)."""

    def __init__(self, node_id: int, sample_period: float) -> None:
        self.node_id = node_id
        self._sample_period = sample_period
        self.statusword: int | None = None  # the newest one that counts
        self.emcy_code: int | None = None
        self.emcy: EmcyError | None = None  # the newest EMCY of a fault: register, vendor bytes
        self.heartbeat_at: float | None = None
        self.heartbeat_timeout: float | None = None  # s, from 0x1017 at configure
        self.nmt_state: str | None = None
        self.controlword = int(Controlword.DISABLE_VOLTAGE)  # the newest sent
        self._code_before_reset: int | None = None  # a fault's code while a reset's outcome is due
        self._fresh_from = 0  # the first SYNC whose statusword counts (after a fault reset)
        self._reset_grace_until = 0.0  # a fault shown before then may predate the reset

    def next_controlword(self) -> int:
        """The controlword one transition closer to OPERATION ENABLED from the newest statusword."""
        if self.emcy_code or self.statusword is None:
            state = Cia402State.FAULT if self.emcy_code else None
        else:
            state = cia402_state(self.statusword)
        command = (
            Controlword.DISABLE_VOLTAGE
            if state is None
            else TOWARD_ENABLED.get(state, Controlword.DISABLE_VOLTAGE)
        )
        if command == Controlword.FAULT_RESET and self.controlword == Controlword.FAULT_RESET:
            return (
                Controlword.DISABLE_VOLTAGE
            )  # bit 7 acts on its rising edge: drop it before the next
        return command

    def resetting(self, fault: int, first_fresh_sync: int) -> None:
        """A fault reset of ``fault`` goes out before SYNC number ``first_fresh_sync``.

        The next statusword and EMCY say whether it took; a fault that stays keeps its code.
        """
        self._code_before_reset = fault
        self._reset_grace_until = time.monotonic() + RESET_GRACE_PERIODS * self._sample_period
        self._fresh_from = first_fresh_sync  # statuswords sampled before the reset's SYNC are stale
        self.statusword = None
        self.emcy_code = None
        self.emcy = None

    def on_statusword(self, statusword: int, sync_number: int) -> None:
        """A statusword sampled at SYNC ``sync_number`` (a repeat's too) drives the state machine,
        unless it was sampled before a fault reset's SYNC."""
        if sync_number >= self._fresh_from:
            self.statusword = statusword
            if not statusword & FAULT_BIT:
                self._code_before_reset = None

    def on_emcy(self, entry: EmcyError) -> None:
        fault = bool(entry.code & 0xFF00)  # 0x00xx: error reset
        self.emcy_code = entry.code if fault else None
        self.emcy = entry if fault else None

    def enabled(self) -> bool:
        """OPERATION ENABLED, OPERATIONAL, and no fault."""
        return (
            self.statusword is not None
            and cia402_state(self.statusword) is Cia402State.OPERATION_ENABLED
            and self.nmt_state == "OPERATIONAL"
            and not self.fault_bits()
        )

    def fault_bits(self) -> int | None:
        """The fault code (EMCY's, or the host's), 0 without one, None before the drive said anything."""
        if self.emcy_code:
            return self.emcy_code
        if self.statusword is not None and self.statusword & FAULT_BIT:
            if self._code_before_reset and time.monotonic() < self._reset_grace_until:
                return 0  # a statusword from before the reset, late (a drive busy at the time)
            return self._code_before_reset or GENERIC_FAULT
        if self.heartbeat_lost():
            return HEARTBEAT_LOST
        if self.statusword is None and self.heartbeat_at is None:
            return None
        return 0

    def heartbeat_lost(self) -> bool:
        if self.heartbeat_timeout is None or self.heartbeat_at is None:
            return False
        return time.monotonic() - self.heartbeat_at > self.heartbeat_timeout

    def fault_text(self) -> str:
        """Why the drive left OPERATION ENABLED, in one line."""
        if self.emcy_code:
            text = f"drive fault: EMCY 0x{self.emcy_code:04X} ({_emcy_text(self.emcy_code)})"
            entry = self.emcy
            if entry is not None:
                # vendors put their own code there (Elmo's with 0xFF00, device specific)
                text += (
                    f", error register 0x{entry.register:02X}, "
                    f"manufacturer bytes {bytes(entry.data).hex(' ').upper()}"
                )
            return text
        if self.statusword is not None and self.statusword & FAULT_BIT:
            return (
                f"drive fault: statusword 0x{self.statusword:04X} has the fault bit (no "
                f"EMCY named a code)"
            )
        if self.heartbeat_lost():
            return (
                f"heartbeat lost: none from node {self.node_id} for more than "
                f"{self.heartbeat_timeout:g} s"
            )
        state = None if self.statusword is None else cia402_state(self.statusword)
        shown = "none" if state is None else state.value
        return (
            f"drive left operation enabled: statusword 0x{self.statusword or 0:04X} "
            f"({shown}), NMT {self.nmt_state}"
        )


def _emcy_text(code: int) -> str:
    return EmcyError(code, 0, b"", 0.0).get_desc() or "no description"
