"""The ODrive personality: CANSimple as 0.5 and 0.6 firmware speak it, input Nm."""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

import can

from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import (
    AxisState,
    ControlMode,
    InputMode,
    ODriveAxisError05,
    ODriveCodec,
    ODriveError,
)
from drivers.pme1r import PME1RFault
from sim.personalities.base import Personality

if TYPE_CHECKING:
    from sim.emulator import Emulator


__all__ = ["ODRIVE_OVERSPEED", "ODrivePersonality"]

#: a fault only the ODrive personality latches: |velocity| beyond vel_limit_tolerance x vel_limit
#: (a bit above PME1RFault's, in the same latched word)
ODRIVE_OVERSPEED = 0x100

#: the emulator's latched faults as each firmware's heartbeat Axis_Error bits; on 0.5 the axis
#: error names the failed part, whose flag (heartbeat bit 40 motor, 56 controller) is set too
_ODRIVE_ERROR_OF_FAULT: dict[str, dict[int, int]] = {
    "0.6": {
        PME1RFault.WATCHDOG_EXPIRED: ODriveError.WATCHDOG_TIMER_EXPIRED,
        # the emulator's choice for a NaN or oversized setpoint
        PME1RFault.COMMAND_INVALID: ODriveError.MISSING_INPUT,
        PME1RFault.AMPLIFIER_FAULT: ODriveError.DRV_FAULT,
        ODRIVE_OVERSPEED: ODriveError.VELOCITY_LIMIT_VIOLATION,
    },
    "0.5": {
        PME1RFault.WATCHDOG_EXPIRED: ODriveAxisError05.WATCHDOG_TIMER_EXPIRED,
        PME1RFault.COMMAND_INVALID: ODriveAxisError05.CONTROLLER_FAILED,  # the emulator's choice
        PME1RFault.AMPLIFIER_FAULT: ODriveAxisError05.MOTOR_FAILED,  # motor error DRV_FAULT
        ODRIVE_OVERSPEED: ODriveAxisError05.CONTROLLER_FAILED,  # controller error OVERSPEED
    },
}
#: ODrive's torque loop runs at 8 kHz; the limiter is re-evaluated this often, s
LIMITER_STEP = 0.001


class ODrivePersonality(Personality):
    """ODrive CANSimple: torque passthrough, encoder estimates every sample, heartbeat, watchdog;
    the torque-mode velocity limiter, the overspeed error and Set_Limits (``config.odrive``)."""

    codec: ODriveCodec
    input_unit = ODriveDrive.INPUT_UNIT

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        self.emulator = emulator
        self.settings = emulator.config.odrive
        self.firmware = self.settings.firmware
        self.codec = ODriveCodec(node_id, self.firmware)
        self.control_mode = ControlMode.POSITION_CONTROL  # ODrive's default after boot
        self.input_mode = InputMode.PASSTHROUGH
        self.vel_limit = self.settings.vel_limit  # turn/s (Set_Limits changes it)
        self.current_lim = self.settings.current_lim  # A (Set_Limits changes it)
        self._last_measurement = (0.0, 0.0)

    def _torque_mode(self) -> bool:
        return (
            self.control_mode == ControlMode.TORQUE_CONTROL
            and self.input_mode == InputMode.PASSTHROUGH
        )

    def limited_torque(self, torque: float, velocity: float) -> float:
        """What ODrive's torque mode applies for setpoint ``torque`` (Nm) at ``velocity`` (rad/s):
        the velocity limiter's band ``(+-vel_limit - vel) * vel_gain``, then the current limit."""
        settings = self.settings
        if settings.enable_torque_mode_vel_limit:
            turns = velocity / (2.0 * math.pi)
            high = (self.vel_limit - turns) * settings.vel_gain
            low = (-self.vel_limit - turns) * settings.vel_gain
            torque = min(max(torque, low), high)
        limit = self.current_lim * settings.torque_constant
        return min(max(torque, -limit), limit)

    def advance_torque(self, dt: float) -> None:
        emulator = self.emulator
        physics, stats = emulator.physics, emulator.machine.stats
        overspeed = self.settings.vel_limit_tolerance * self.vel_limit * 2.0 * math.pi  # rad/s
        while dt > 0:
            h = min(LIMITER_STEP, dt)
            velocity = physics.state.motor_velocity
            if stats.enabled and self.settings.enable_overspeed_error and abs(velocity) > overspeed:
                emulator.machine.latch(ODRIVE_OVERSPEED)
            torque = (
                self.limited_torque(emulator.machine.command, velocity) if stats.enabled else 0.0
            )
            stats.applied_input = torque
            physics.advance_torque(torque, h)
            dt -= h

    def on_frame(self, frame: can.Message) -> None:
        if not self.codec.owns(frame):
            return
        emulator = self.emulator
        if frame.is_remote_frame:  # a request for a cyclic message: answer it now
            name = self.codec.name_of(frame)
            if name == "Get_Encoder_Estimates":
                emulator.send_raw(self._estimates(*self._last_measurement))
            elif name == "Get_Torques":
                emulator.send_raw(self._torques())
            elif name == "Get_Error":  # 0.6: every latched fault disarmed the axis
                error = self._axis_error()
                emulator.send_raw(
                    self.codec.encode("Get_Error", {"Active_Errors": error, "Disarm_Reason": error})
                )
            elif name == "Get_Version":
                major, minor, revision = self.settings.version
                version = {
                    "Protocol_Version": 2,
                    "Hw_Version_Major": 4,
                    "Hw_Version_Minor": 4,
                    "Hw_Version_Variant": 0,
                    "Fw_Version_Major": major,
                    "Fw_Version_Minor": minor,
                    "Fw_Version_Revision": revision,
                    "Fw_Version_Unreleased": 0,
                }
                emulator.send_raw(self.codec.encode("Get_Version", version))
            return
        name, signals = self.codec.decode(frame, check_ranges=False)
        if name == "Set_Axis_State":
            state = int(signals["Axis_Requested_State"])
            if state == AxisState.CLOSED_LOOP_CONTROL:
                emulator.machine.enable()
            elif state == AxisState.IDLE:
                emulator.machine.disable()
        elif name == "Set_Controller_Mode":
            self.control_mode = (
                ControlMode(int(signals["Control_Mode"]))
                if int(signals["Control_Mode"]) in ControlMode._value2member_map_
                else ControlMode.VOLTAGE_CONTROL
            )
            self.input_mode = (
                InputMode.PASSTHROUGH
                if int(signals["Input_Mode"]) == InputMode.PASSTHROUGH
                else InputMode.INACTIVE
            )
        elif name == "Set_Input_Torque":
            emulator.machine.on_command(
                float(signals["Input_Torque"]), input_allowed=self._torque_mode()
            )
        elif name == "Set_Limits":
            velocity, current = float(signals["Velocity_Limit"]), float(signals["Current_Limit"])
            if math.isfinite(velocity) and velocity > 0 and math.isfinite(current) and current > 0:
                self.vel_limit, self.current_lim = velocity, current
        elif name == "Clear_Errors":
            emulator.machine.clear_faults()

    def _estimates(self, position: float, velocity: float) -> can.Message:
        two_pi = 2.0 * math.pi
        return self.codec.encode(
            "Get_Encoder_Estimates",
            {"Pos_Estimate": position / two_pi, "Vel_Estimate": velocity / two_pi},
            strict=False,
        )

    def _torques(self) -> can.Message:
        # Torque_Target: the controller's torque after its limiting, what the motor is asked for now
        emulator = self.emulator
        velocity = emulator.physics.state.motor_velocity
        enabled = emulator.machine.stats.enabled
        target = self.limited_torque(emulator.machine.command, velocity) if enabled else 0.0
        signals = {"Torque_Target": target, "Torque_Estimate": emulator.physics.state.motor_torque}
        return self.codec.encode("Get_Torques", signals, strict=False)

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        self._last_measurement = (position, velocity)
        frames = [self._estimates(position, velocity)]
        if self.firmware == "0.6" and self.settings.torques_msg:
            frames.append(self._torques())  # after the estimates: ODrive's cyclic messages go by id
        return frames

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        # float32 estimates can carry what a scaled integer cannot: NaN, infinities, 2e5 rev/s
        frames = self.feedback_frames(index, position, velocity)
        data = bytearray(frames[0].data)
        offset, value = ((0, math.nan), (4, math.inf), (0, -math.inf), (4, 2e5))[variant]
        data[offset : offset + 4] = struct.pack("<f", value)
        frames[0].data = data
        return frames

    def _axis_error(self) -> int:
        """The latched faults as this firmware's Axis_Error bits."""
        faults, error = self.emulator.machine.stats.faults, 0
        for fault, bit in _ODRIVE_ERROR_OF_FAULT[self.firmware].items():
            if faults & fault:
                error |= int(bit)  # OR: two faults may name one bit (0.5's CONTROLLER_FAILED)
        return error

    def heartbeat_frames(self) -> list[can.Message]:
        stats = self.emulator.machine.stats
        error = self._axis_error()
        state = AxisState.CLOSED_LOOP_CONTROL if stats.enabled else AxisState.IDLE
        if self.firmware == "0.5":
            motor = bool(stats.faults & PME1RFault.AMPLIFIER_FAULT)
            controller = bool(stats.faults & (PME1RFault.COMMAND_INVALID | ODRIVE_OVERSPEED))
            signals = {
                "Axis_Error": error,
                "Axis_State": int(state),
                "Motor_Error_Flag": int(motor),
                "Encoder_Error_Flag": 0,
                "Controller_Error_Flag": int(controller),
                "Trajectory_Done_Flag": 1,
            }
        else:
            signals = {
                "Axis_Error": error,
                "Axis_State": int(state),
                "Procedure_Result": 0,
                "Trajectory_Done_Flag": 1,
            }
        return [self.codec.encode("Heartbeat", signals)]
