"""The CiA 402 state machine as the emulated drive runs it, over the emulator's shared one.

The controlword's transitions (disable voltage, quick stop, shutdown, switch on, enable and
disable operation; fault reset on bit 7's rising edge), the statusword each state shows and the
EMCY error code of each latched emulator fault. OPERATION ENABLED is the shared machine's ENABLED:
entering it asks that machine to enable (a latched fault refuses), leaving it disables; a latch
there puts this one in FAULT with its EMCY. How the controlword arrives (SDO, RPDO at a SYNC) is
the personality's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import canopen

from drivers.cia402_profile import FAULT_BIT, MODES, Cia402State, Controlword
from drivers.pme1r import PME1RFault

if TYPE_CHECKING:
    from sim.emulator import Emulator

__all__ = ["EMCY_OF_FAULT", "MODE_BITS", "STATUSWORD", "Cia402Machine"]

#: the EMCY error code (CiA 301 / 402) the drive sends for each latched emulator fault
EMCY_OF_FAULT = {
    PME1RFault.WATCHDOG_EXPIRED: 0x8250,  # RPDO time-out: no target for watchdog_timeout s
    PME1RFault.COMMAND_INVALID: 0x6320,  # parameter error: a target beyond the torque limit
    PME1RFault.AMPLIFIER_FAULT: 0x2310,  # continuous over-current (the drive_fault knob)
}
#: statusword (0x6041) of each state: the state bits, voltage enabled (bit 4), remote (bit 9)
STATUSWORD = {
    Cia402State.SWITCH_ON_DISABLED: 0x0250,
    Cia402State.READY_TO_SWITCH_ON: 0x0231,
    Cia402State.SWITCHED_ON: 0x0233,
    Cia402State.OPERATION_ENABLED: 0x0237,
    Cia402State.QUICK_STOP_ACTIVE: 0x0217,
    Cia402State.FAULT: 0x0218,
}
assert STATUSWORD[Cia402State.FAULT] & FAULT_BIT
#: 0x6502 bit of each torque mode this drive runs (0x6060 value -> bit)
MODE_BITS = dict(MODES.values())


class Cia402Machine:
    """One node's CiA 402 state, its mode of operation (0x6060) and its error code (0x603F).

    ``quick_stop_option`` reads 0x605A when a transition needs it (only leaving QUICK STOP ACTIVE).
    """

    def __init__(
        self, emulator: Emulator, node: canopen.LocalNode, quick_stop_option: Callable[[], int]
    ) -> None:
        self.emulator = emulator
        self.node = node
        self._quick_stop_option = quick_stop_option
        self.state = Cia402State.SWITCH_ON_DISABLED  # "not ready to switch on" passes at power-up
        self.mode = 0
        self.error_code = 0
        self._controlword = 0
        self.transitions: list[tuple[str, str]] = []  # (from, to) state values, for tests

    @property
    def statusword(self) -> int:
        return STATUSWORD[self.state]

    def torque_allowed(self) -> bool:
        """Whether a target torque applies: OPERATION ENABLED in a torque mode."""
        return self.state is Cia402State.OPERATION_ENABLED and self.mode in MODE_BITS

    def on_controlword(self, controlword: int) -> None:
        previous, self._controlword = self._controlword, controlword
        state = self.state
        if state is Cia402State.FAULT:
            if controlword & Controlword.FAULT_RESET and not previous & Controlword.FAULT_RESET:
                self._fault_reset()
            return
        if controlword & Controlword.FAULT_RESET:
            return
        command = controlword & 0x0F
        target = state
        if not command & 0x02:  # disable voltage
            target = Cia402State.SWITCH_ON_DISABLED
        elif not command & 0x04:  # quick stop
            quick = state is Cia402State.OPERATION_ENABLED
            target = Cia402State.QUICK_STOP_ACTIVE if quick else Cia402State.SWITCH_ON_DISABLED
            if state is Cia402State.QUICK_STOP_ACTIVE:
                target = state
        elif command & 0x07 == 0x06:  # shutdown
            if state in (
                Cia402State.SWITCH_ON_DISABLED,
                Cia402State.SWITCHED_ON,
                Cia402State.OPERATION_ENABLED,
            ):
                target = Cia402State.READY_TO_SWITCH_ON
        elif command == 0x07:  # switch on, or disable operation
            if state in (Cia402State.READY_TO_SWITCH_ON, Cia402State.OPERATION_ENABLED):
                target = Cia402State.SWITCHED_ON
        elif command == 0x0F:  # enable operation (from READY TO SWITCH ON through SWITCHED ON)
            # transition 16 (quick stop active -> enabled) only with quick stop options 5..8
            back = state is Cia402State.QUICK_STOP_ACTIVE and 5 <= self._quick_stop_option() <= 8
            if back or state in (Cia402State.READY_TO_SWITCH_ON, Cia402State.SWITCHED_ON):
                target = Cia402State.OPERATION_ENABLED
        if target is Cia402State.OPERATION_ENABLED and self.mode not in MODE_BITS:
            target = Cia402State.SWITCHED_ON  # no torque mode chosen: the drive will not enable
        self._enter(target)

    def _enter(self, target: Cia402State) -> None:
        if target is self.state:
            return
        machine = self.emulator.machine
        if target is Cia402State.OPERATION_ENABLED:
            machine.enable()
            if not machine.stats.enabled:  # refused: a latched fault
                return
        elif self.state is Cia402State.OPERATION_ENABLED:
            machine.disable()
        self.transitions.append((self.state.value, target.value))
        self.state = target

    def on_latch(self, fault: int) -> None:
        """The emulator latched ``fault`` (watchdog, invalid target, amplifier): FAULT, and EMCY."""
        if self.state is Cia402State.FAULT:
            return
        self.transitions.append((self.state.value, Cia402State.FAULT.value))
        self.state = Cia402State.FAULT
        self.error_code = next((code for bit, code in EMCY_OF_FAULT.items() if fault & bit), 0x1000)
        if self.node.nmt.state in ("OPERATIONAL", "PRE-OPERATIONAL"):
            self.node.emcy.send(self.error_code, 0x01)

    def _fault_reset(self) -> None:
        machine = self.emulator.machine
        machine.clear_faults()
        if machine.stats.faults:
            return  # the cause persists (drive_fault knob): the drive stays in FAULT
        self.transitions.append((Cia402State.FAULT.value, Cia402State.SWITCH_ON_DISABLED.value))
        self.state = Cia402State.SWITCH_ON_DISABLED
        self.error_code = 0
        self.node.emcy.reset()
