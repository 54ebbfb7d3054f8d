"""The facts of CiA 301 and CiA 402 that the driver and the emulator's personality share.

The state machine of CiA 402 (the controlword's commands, the states the statusword shows, the
step toward OPERATION ENABLED), the torque modes, the SYNC's COB-ID, the abort codes, and the
object dictionary both ends read (``drivers/cia402.eds``).
"""

from __future__ import annotations

import enum
import math
from pathlib import Path

__all__ = [
    "ABORT_DEVICE_STATE",
    "ABORT_NOT_MAPPABLE",
    "ABORT_NO_OBJECT",
    "ABORT_PDO_LENGTH",
    "ABORT_UNSUPPORTED_ACCESS",
    "ABORT_VALUE_RANGE",
    "EDS_PATH",
    "FAULT_BIT",
    "MODES",
    "PDO_NOT_VALID",
    "SYNC_ID",
    "TOWARD_ENABLED",
    "TWO_PI",
    "Cia402State",
    "Controlword",
    "cia402_state",
]

EDS_PATH = Path(__file__).with_name("cia402.eds")
SYNC_ID = 0x80  # CiA 301's default COB-ID SYNC (0x1005)
TWO_PI = 2.0 * math.pi
#: CiA 402 torque modes: config name -> (0x6060 value, 0x6502 bit)
MODES = {"cst": (10, 9), "tq": (4, 3)}
#: bit 31 of a PDO's COB-ID (0x14xx/0x18xx sub 1): the PDO is not valid (disabled)
PDO_NOT_VALID = 0x80000000
#: CiA 301 SDO abort codes
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022  # e.g. 0x1019 written while 0x1006 is not 0


class Controlword(enum.IntEnum):
    """The controlword commands of the CiA 402 state machine (0x6040)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


class Cia402State(enum.Enum):
    """The states of the CiA 402 state machine, as the statusword (0x6041) shows them."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value, state) of the statusword, CiA 402 table 30
_STATES = (
    (0x4F, 0x00, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, Cia402State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, Cia402State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, Cia402State.SWITCHED_ON),
    (0x6F, 0x27, Cia402State.OPERATION_ENABLED),
    (0x6F, 0x07, Cia402State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, Cia402State.FAULT),
)
FAULT_BIT = 0x0008


def cia402_state(statusword: int) -> Cia402State | None:
    """The state a statusword shows; None for a combination the profile does not define."""
    for mask, value, state in _STATES:
        if statusword & mask == value:
            return state
    return None


#: the controlword that moves each state one step toward OPERATION ENABLED
TOWARD_ENABLED = {
    Cia402State.FAULT: Controlword.FAULT_RESET,
    Cia402State.SWITCH_ON_DISABLED: Controlword.SHUTDOWN,
    Cia402State.READY_TO_SWITCH_ON: Controlword.SWITCH_ON,
    Cia402State.SWITCHED_ON: Controlword.ENABLE_OPERATION,
    Cia402State.OPERATION_ENABLED: Controlword.ENABLE_OPERATION,
    Cia402State.QUICK_STOP_ACTIVE: Controlword.DISABLE_VOLTAGE,
}
