"""The PME1R personality: ``drivers/pme1r.dbc``, input V, sample counter, heartbeat and status."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import can

from drivers.pme1r import (
    PME1RCodec,
    PME1RDrive,
    PME1RFault,
    PME1RRequest,
    PME1RState,
    PME1RStatus,
    wrapped,
)
from sim.personalities.base import Personality

if TYPE_CHECKING:
    from sim.emulator import Emulator


__all__ = ["PME1RPersonality"]

VELOCITY_FRAME_LIMIT = 327.67  # rad/s, the PME1R Velocity signal's range


class PME1RPersonality(Personality):
    codec: PME1RCodec
    input_unit = PME1RDrive.INPUT_UNIT

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        self.emulator = emulator
        self.codec = PME1RCodec(node_id)
        self._last_sequence: int | None = None
        self._heartbeats = 0
        self._last_rejected = False

    def on_frame(self, frame: can.Message) -> None:
        if not self.codec.owns(frame):
            return
        name, signals = self.codec.decode(frame, check_ranges=False)
        emulator = self.emulator
        if name == "PME1R_Control":
            request = int(signals["Request"])
            if request == PME1RRequest.ENABLE:
                emulator.machine.enable()
            elif request == PME1RRequest.DISABLE:
                emulator.machine.disable()
            elif request == PME1RRequest.CLEAR_FAULTS:
                emulator.machine.clear_faults()
        elif name == "PME1R_Command":
            sequence = int(signals["Sequence"])
            if self._last_sequence is not None:
                emulator.machine.stats.command_sequence_gaps += (
                    sequence - self._last_sequence - 1
                ) % 256
            self._last_sequence = sequence
            flagged_before = emulator.machine.stats.commands_flagged
            emulator.machine.on_command(float(signals["Voltage"]))
            self._last_rejected = emulator.machine.stats.commands_flagged > flagged_before

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        stats = self.emulator.machine.stats
        status = 0
        if stats.enabled:
            status |= PME1RStatus.ENABLED
        if stats.faults:
            status |= PME1RStatus.FAULT
        if stats.faults & PME1RFault.WATCHDOG_EXPIRED:
            status |= PME1RStatus.WATCHDOG_TRIPPED
        if self._last_rejected:
            status |= PME1RStatus.COMMAND_REJECTED
        if abs(stats.applied_input) >= self.emulator.config.plant.voltage_limit:
            status |= PME1RStatus.VOLTAGE_SATURATED
        if abs(velocity) > VELOCITY_FRAME_LIMIT:
            status |= PME1RStatus.VELOCITY_SATURATED
            velocity = math.copysign(VELOCITY_FRAME_LIMIT, velocity)
        position_wrapped = wrapped(position)
        signals = {
            "Position": position_wrapped,
            "Velocity": velocity,
            "Counter": index % 256,
            "Status": int(status),
        }
        return [self.codec.encode("PME1R_Feedback", signals, strict=False)]

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        # the position spans all of int32, so only these are outside the DBC: velocity raw -32768
        # (never sent), status bits 6-7 (always zero)
        (frame,) = self.feedback_frames(index, position, velocity)
        data = bytearray(frame.data)
        if variant in (0, 3):
            data[4:6] = (-32768).to_bytes(2, "little", signed=True)
        if variant in (1, 3):
            data[7] |= 0x40
        if variant == 2:
            data[7] |= 0x80
        frame.data = data
        return [frame]

    def heartbeat_frames(self) -> list[can.Message]:
        stats = self.emulator.machine.stats
        state = (
            PME1RState.FAULT
            if stats.faults
            else PME1RState.ENABLED
            if stats.enabled
            else PME1RState.DISABLED
        )
        self._heartbeats += 1
        signals = {
            "State": int(state),
            "Faults": int(stats.faults),
            "AppliedVoltage": max(-10.0, min(10.0, stats.applied_input)),
            "CommandCount": stats.commands_received % 65536,
            "HeartbeatCounter": self._heartbeats % 256,
        }
        return [self.codec.encode("PME1R_Heartbeat", signals)]
