"""Driver for ODrive CANSimple (firmware 0.6; ODrive S1/Pro/Micro), torque input in Nm.

Classic CAN, 11-bit ids ``node_id << 5 | cmd_id``, little-endian, float32 (``drivers/odrive_cansimple.dbc``).
Activation: ``Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH)``, ``Set_Input_Torque(0)``,
``Set_Axis_State(CLOSED_LOOP_CONTROL)``, then wait for the heartbeat to confirm. Deactivation:
``Set_Input_Torque(0)``, ``Set_Axis_State(IDLE)``. The service calls :meth:`command` every tick: that
feeds ODrive's watchdog. Rev and rev/s are converted to rad and rad/s here and nowhere else.

ODrive's encoder estimates carry no sample counter: ``Feedback.sample_time`` is the reception time,
lost samples are estimated from the samples due at the drive's period since the first against those
received (the counter advances over them), and a frame stamped no later than the previous one counts
as repeated. The estimate assumes the drive's clock and the host's agree (100 ppm apart: one phantom
loss per 10,000 samples).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can

from drivers.base import ACTIVATE_TIMEOUT_S, Drive, Feedback, require_node_id
from drivers.errors import DecodeError
from drivers.dbc import DbcCodec, Signals

__all__ = ["DBC_PATH", "AxisState", "ControlMode", "InputMode", "ODriveCodec", "ODriveDrive", "ODriveError"]

DBC_PATH = Path(__file__).with_name("odrive_cansimple.dbc")
TWO_PI = 2.0 * math.pi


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
    """The ``Axis_Error`` bits (ODriveError, firmware 0.6) this project names."""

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
    CURRENT_LIMIT_VIOLATION = 0x1000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    WATCHDOG_TIMER_EXPIRED = 0x01000000
    ESTOP_REQUESTED = 0x02000000


class ODriveCodec(DbcCodec):
    """The CANSimple DBC for one node (ids ``node_id << 5 | cmd_id``)."""

    def __init__(self, node_id: int) -> None:
        super().__init__(DBC_PATH, node_offset=require_node_id(node_id, ODriveDrive.HIGHEST_NODE_ID) << 5)
        self.node_id = node_id

    def set_input_torque(self, torque_nm: float) -> can.Message:
        return self.encode("Set_Input_Torque", {"Input_Torque": torque_nm})

    def set_axis_state(self, state: AxisState) -> can.Message:
        return self.encode("Set_Axis_State", {"Axis_Requested_State": int(state)})

    def set_controller_mode(self, control: ControlMode, input_mode: InputMode) -> can.Message:
        return self.encode("Set_Controller_Mode", {"Control_Mode": int(control), "Input_Mode": int(input_mode)})

    def clear_errors(self) -> can.Message:
        return self.encode("Clear_Errors", {"Identify": 0})


class ODriveDrive(Drive):
    """One ODrive axis on CAN in torque control: input torque, Nm; feedback in rad and rad/s."""

    PROTOCOL = "odrive"
    INPUT_UNIT = "Nm"
    INPUT_RANGE = 100.0  # Nm, what the project allows an ODrive axis to be commanded
    HIGHEST_NODE_ID = 63
    DBC_PATH = DBC_PATH
    INPUT_SIGNAL = ("Set_Input_Torque", "Input_Torque")

    def __init__(
        self,
        bus_config: Mapping[str, Any] | None = None,
        *,
        bus: can.BusABC | None = None,
        node_id: int = 0,
        input_limit: float,
        sample_period: float = 0.01,
        activate_timeout: float = ACTIVATE_TIMEOUT_S,
    ) -> None:
        super().__init__(
            bus_config, bus, input_limit=input_limit, sample_period=sample_period, activate_timeout=activate_timeout
        )
        self.codec = ODriveCodec(node_id)
        self._counter = 0
        self._last_received_at: float | None = None
        self._first_received_at = 0.0
        self._accepted = 0  # estimates frames since the first
        self._deficit = 0  # most samples ever missing against the drive's period: the lost so far

    @property
    def node_id(self) -> int:
        return self.codec.node_id

    # --- Drive hooks --------------------------------------------------------------------------
    def _clear_faults_frame(self) -> can.Message:
        return self.codec.clear_errors()

    def _enable_frames(self) -> list[can.Message]:
        return [
            self.codec.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH),
            self.codec.set_input_torque(0.0),
            self.codec.set_axis_state(AxisState.CLOSED_LOOP_CONTROL),
        ]

    def _disable_frames(self) -> list[can.Message]:
        return [self.codec.set_input_torque(0.0), self.codec.set_axis_state(AxisState.IDLE)]

    def _input_frame(self, u: float) -> can.Message:
        return self.codec.set_input_torque(u)

    def _drive_enabled(self) -> bool:
        return (
            self._heartbeat is not None
            and int(self._heartbeat["Axis_State"]) == AxisState.CLOSED_LOOP_CONTROL
            and int(self._heartbeat["Axis_Error"]) == 0
        )

    def _drive_fault_bits(self) -> int | None:
        return None if self._heartbeat is None else int(self._heartbeat["Axis_Error"])

    def _status_enabled(self, status: int) -> bool:
        # a sample's status is the axis state of the newest heartbeat (the estimates carry none)
        return status == AxisState.CLOSED_LOOP_CONTROL and self._drive_fault_bits() in (0, None)

    def _handle(self, message: can.Message, received_at: float) -> None:
        if not self.codec.owns(message) or message.is_remote_frame:
            return  # another node's frame, or a remote request (ours or another host's)
        try:
            name, signals = self.codec.decode(message)
        except DecodeError:
            self._counts["rejected"] += 1
            return
        if name == "Get_Encoder_Estimates":
            self._on_estimates(signals, received_at)
        elif name == "Heartbeat":
            self._heartbeat = signals

    def _on_estimates(self, signals: Signals, received_at: float) -> None:
        lost = 0
        if self._last_received_at is None:
            self._first_received_at = received_at
        else:
            if received_at <= self._last_received_at:
                self._counts["repeated"] += 1
                return
            # Samples due since the first against samples seen: reception jitter beyond half a period
            # then costs one phantom loss in all (not one per late frame, as gap by gap would), and a
            # real loss advances the counter, so the observer's dt spans it
            due = round((received_at - self._first_received_at) / self.sample_period) + 1
            deficit = due - (self._accepted + 1)
            if deficit > self._deficit:
                lost, self._deficit = deficit - self._deficit, deficit
        self._counts["lost"] += lost
        self._accepted += 1
        self._last_received_at = received_at
        self._counter += 1 + lost
        self._newest = Feedback(
            sample_time=received_at,
            position=float(signals["Pos_Estimate"]) * TWO_PI,
            velocity=float(signals["Vel_Estimate"]) * TWO_PI,
            counter=self._counter,
            status=0 if self._heartbeat is None else int(self._heartbeat["Axis_State"]),
            received_at=received_at,
        )
        self._new_samples.append(self._newest)
        self._counts["new"] += 1

