"""ODrive's CANSimple protocol (firmware 0.6: S1/Pro/Micro; 0.5: ODrive v3): its frames and names.

Classic CAN, 11-bit ids ``node_id << 5 | cmd_id``, little-endian, float32:
``drivers/odrive_cansimple.dbc`` (0.6) and ``drivers/odrive_cansimple_fw05.dbc`` (0.5), ids, bit
positions and DLCs as ODrive's own DBCs. Commands go out with ODrive's DLC (8; Clear_Errors 1 on 0.6, 0 on 0.5); received frames may be
as short as the bytes their signals span (ODrive's own examples send a 4-byte Set_Axis_State).
The enums are ODrive's own (axis state, control and input mode, each firmware's Axis_Error bits);
the driver that speaks it is :class:`drivers.odrive.ODriveDrive`, the emulator's
:class:`sim.personalities.odrive.ODrivePersonality`.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Literal

import can

from drivers.base import require_node_id
from drivers.dbc import DbcCodec
from drivers.errors import DriveError

__all__ = [
    "AXIS_ERRORS",
    "DBC_PATHS",
    "FIRMWARES",
    "HIGHEST_NODE_ID",
    "AxisState",
    "ControlMode",
    "InputMode",
    "ODriveAxisError05",
    "ODriveCodec",
    "ODriveError",
    "name_errors",
]

Firmware = Literal["0.6", "0.5"]
FIRMWARES: tuple[Firmware, ...] = ("0.6", "0.5")
DBC_PATHS: dict[str, Path] = {
    "0.6": Path(__file__).with_name("odrive_cansimple.dbc"),
    "0.5": Path(__file__).with_name("odrive_cansimple_fw05.dbc"),
}
DBC_PATH = DBC_PATHS["0.6"]
#: CANSimple's node ids are 6 bits (``node_id << 5 | cmd_id``)
HIGHEST_NODE_ID = 63


class AxisState(enum.IntEnum):
    UNDEFINED = 0
    IDLE = 1
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1


class ODriveError(enum.IntFlag):
    """The heartbeat's ``Axis_Error`` bits on firmware 0.6 (ODrive's ``ODriveError``)."""

    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    REQUESTED_CURRENT_TOO_HIGH = 0x20000  # 0.6.11 (the odrive package's enum), not 0.6.10's DBC
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000
    SPINOUT_DETECTED = 0x04000000
    BRAKE_RESISTOR_DISARMED = 0x08000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class ODriveAxisError05(enum.IntFlag):
    """The heartbeat's ``Axis_Error`` bits on firmware 0.5 (``AxisError``; the motor, encoder and
    controller have their own error words, flagged in the heartbeat's bytes 5-7): 0.5.6's DBC, and
    the bits earlier 0.5 releases had (the odrive package's legacy ``AxisError``), none of which
    0.5.6 reuses."""

    INVALID_STATE = 0x1
    DC_BUS_UNDER_VOLTAGE = 0x2  # earlier 0.5 releases
    DC_BUS_OVER_VOLTAGE = 0x4  # earlier 0.5 releases
    CURRENT_MEASUREMENT_TIMEOUT = 0x8  # earlier 0.5 releases
    BRAKE_RESISTOR_DISARMED = 0x10  # earlier 0.5 releases
    MOTOR_DISARMED = 0x20  # earlier 0.5 releases
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    POS_CTRL_DURING_SENSORLESS = 0x400  # earlier 0.5 releases
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


#: the Axis_Error flags of each firmware
AXIS_ERRORS: dict[str, type[enum.IntFlag]] = {"0.6": ODriveError, "0.5": ODriveAxisError05}


def name_errors(bits: int, firmware: str) -> str:
    """``bits`` of a heartbeat's Axis_Error as ``0x... (NAME|NAME)`` in ``firmware``'s names."""
    flags = AXIS_ERRORS[firmware]
    names = [member.name for member in flags if bits & member.value and member.name]
    unknown = bits & ~sum(member.value for member in flags)
    if unknown:
        names.append(f"0x{unknown:x}")
    return f"0x{bits:x}" + (f" ({'|'.join(names)})" if names else "")


class ODriveCodec(DbcCodec):
    """The CANSimple DBC of one firmware for one node (ids ``node_id << 5 | cmd_id``)."""

    ACCEPT_SHORT = True

    def __init__(self, node_id: int, firmware: str = "0.6") -> None:
        if firmware not in DBC_PATHS:
            raise DriveError(f"firmware: one of {', '.join(FIRMWARES)}, got {firmware!r}")
        offset = require_node_id(node_id, HIGHEST_NODE_ID) << 5
        super().__init__(DBC_PATHS[firmware], node_offset=offset)
        self.node_id = node_id
        self.firmware = firmware
        self.axis_errors = AXIS_ERRORS[firmware]
        # Identify is optional: 0.5's Clear_Errors has no data, and hosts written for it send none
        self.lengths["Clear_Errors"] = (0, self.lengths["Clear_Errors"][1])

    def has(self, name: str) -> bool:
        """Whether this firmware's protocol has message ``name``."""
        return name in self._by_name

    def set_input_torque(self, torque_nm: float) -> can.Message:
        return self.encode("Set_Input_Torque", {"Input_Torque": torque_nm})

    def set_axis_state(self, state: AxisState) -> can.Message:
        return self.encode("Set_Axis_State", {"Axis_Requested_State": int(state)})

    def set_controller_mode(self, control: ControlMode, input_mode: InputMode) -> can.Message:
        return self.encode(
            "Set_Controller_Mode", {"Control_Mode": int(control), "Input_Mode": int(input_mode)}
        )

    def set_limits(self, velocity_limit: float, current_limit: float) -> can.Message:
        """``Set_Limits``: the controller's ``vel_limit`` (rev/s), the motor's current limit (A)."""
        signals = {"Velocity_Limit": velocity_limit, "Current_Limit": current_limit}
        return self.encode("Set_Limits", signals)

    def clear_errors(self) -> can.Message:
        return self.encode("Clear_Errors", {"Identify": 0} if self.firmware == "0.6" else {})

    def request(self, name: str) -> can.Message:
        """A remote request (RTR) for message ``name`` (Get_Version, Get_Torques, ...)."""
        return can.Message(
            arbitration_id=self.frame_id(name),
            is_extended_id=False,
            is_remote_frame=True,
            dlc=self.lengths[name][1],
        )
