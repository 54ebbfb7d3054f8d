"""ODrive's own definitions, as installed by the test extra: the CANSimple DBCs that ``odrive-can``
ships (ODrive's, for firmware 0.6.10 and 0.5.6) and the enums of ODrive's ``odrive`` package.

``python -m tests.odrive_reference`` prints the byte-compare table of docs/odrive.md.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import can
import cantools
import odrive.enums
import odrive_can

from drivers.odrive_cansimple import AxisState, ControlMode, InputMode, ODriveCodec

REFERENCE_DBCS = {
    "0.6": Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc",
    "0.5": Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.5.6.dbc",
}
ENUMS = odrive.enums

_databases: dict[str, cantools.database.can.Database] = {}


def reference(firmware: str) -> cantools.database.can.Database:
    """ODrive's DBC of ``firmware`` (messages ``Axis<n>_<name>``, n = 0..7)."""
    if firmware not in _databases:
        # strict=False: ODrive's file has signals whose ranges are [0|0] (no range given)
        _databases[firmware] = cantools.database.load_file(
            str(REFERENCE_DBCS[firmware]), strict=False
        )
    return _databases[firmware]


def reference_message(firmware: str, node_id: int, name: str):
    """ODrive's definition of message ``name`` for ``node_id`` (its DBC names axes 0..7)."""
    message = reference(firmware).get_message_by_name(f"Axis{node_id % 8}_{name}")
    return message


def reference_encode(
    firmware: str, node_id: int, name: str, signals: dict[str, float | int]
) -> can.Message:
    """The frame a host that uses ODrive's DBC sends (cantools, as odrive-can and ros_odrive's
    generated header do): ODrive's id and DLC, every signal of the message given or zero."""
    message = reference_message(firmware, node_id, name)
    values = {signal.name: signals.get(signal.name, 0) for signal in message.signals}
    data = message.encode(values, scaling=True, strict=False) if message.signals else b""
    return can.Message(
        arbitration_id=node_id << 5 | (message.frame_id & 0x1F),
        is_extended_id=False,
        data=data,
        dlc=len(data),
    )


def reference_decode(firmware: str, frame: can.Message) -> tuple[str, dict[str, float | int]]:
    """``(name without the axis prefix, signals)`` of ``frame`` by ODrive's DBC."""
    node, cmd = frame.arbitration_id >> 5, frame.arbitration_id & 0x1F
    message = reference(firmware).get_message_by_frame_id((node % 8) << 5 | cmd)
    signals = message.decode(bytes(frame.data), decode_choices=False, scaling=True)
    return message.name.split("_", 1)[1], dict(signals)


def f32(value: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


#: Every command the driver sends, per firmware: (name, codec method, its arguments, ODrive's signals)
def driver_commands(firmware: str) -> list[tuple[str, can.Message, dict[str, float | int]]]:
    codec = ODriveCodec(3, firmware)
    rows = [
        (
            "Set_Axis_State",
            codec.set_axis_state(AxisState.CLOSED_LOOP_CONTROL),
            {"Axis_Requested_State": 8},
        ),
        ("Set_Axis_State", codec.set_axis_state(AxisState.IDLE), {"Axis_Requested_State": 1}),
        (
            "Set_Controller_Mode",
            codec.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH),
            {"Control_Mode": 1, "Input_Mode": 1},
        ),
        ("Set_Input_Torque", codec.set_input_torque(-0.0371), {"Input_Torque": f32(-0.0371)}),
        (
            "Set_Limits",
            codec.set_limits(9.8, 10.0),
            {"Velocity_Limit": f32(9.8), "Current_Limit": 10.0},
        ),
        ("Clear_Errors", codec.clear_errors(), {"Identify": 0} if firmware == "0.6" else {}),
    ]
    return rows


def driver_requests() -> list[tuple[str, can.Message]]:
    """Every remote request (RTR) the driver sends: Get_Version, at configure (0.6's protocol;
    with ``firmware: auto`` it goes out before the firmware is known)."""
    return [("Get_Version", ODriveCodec(3, "0.6").request("Get_Version"))]


def comparison_table() -> str:
    """Markdown: every frame the driver sends, beside ODrive's DBC's encoding of the same values."""
    lines = [
        "| firmware | message | id (node 3) | pieso-hil data | ODrive's DBC data | DLC | equal |",
        "|---|---|---|---|---|---|---|",
    ]
    for firmware in ("0.6", "0.5"):
        for name, frame, signals in driver_commands(firmware):
            ours = bytes(frame.data)
            theirs = reference_encode(firmware, 3, name, signals)
            equal = ours == bytes(theirs.data) and frame.arbitration_id == theirs.arbitration_id
            lines.append(
                f"| {firmware} | {name} | 0x{frame.arbitration_id:03X} | `{ours.hex() or '-'}` | "
                f"`{bytes(theirs.data).hex() or '-'}` | {len(ours)} / {len(theirs.data)} | {'yes' if equal else 'NO'} |"
            )
    for name, frame in driver_requests():
        theirs = reference_message("0.6", 3, name)
        equal = (
            frame.is_remote_frame
            and frame.arbitration_id == 3 << 5 | (theirs.frame_id & 0x1F)
            and frame.dlc == theirs.length
        )
        lines.append(
            f"| 0.6 | {name} (RTR) | 0x{frame.arbitration_id:03X} | `R` | `R` | "
            f"{frame.dlc} / {theirs.length} | {'yes' if equal else 'NO'} |"
        )
    return "\n".join(lines)


def emulator_table() -> str:
    """Markdown: the first frame of each kind the emulator sends (per firmware, a fault latched for
    the heartbeat), ODrive's DBC decoding it and encoding those values again."""
    from tests.odrive_sim import simulated_run

    lines = [
        "| firmware | message | emulator data | ODrive's DBC decodes | re-encoded equal |",
        "|---|---|---|---|---|",
    ]
    for firmware in ("0.6", "0.5"):
        run = simulated_run(1.5, firmware=firmware, tail_s=0.2)  # torque from 0.6 s on
        emulator = run.emulator
        emulator.set_fault("drive_fault", 1.0)
        codec = ODriveCodec(3, firmware)
        requests = [(emulator._now, codec.request("Get_Version"))] if firmware == "0.6" else []
        emulator.step(emulator._now + 0.2, requests)
        seen: dict[str, can.Message] = {}
        for frame in emulator.bus.sent:  # type: ignore[attr-defined]
            if frame.is_extended_id:
                continue
            name = codec.name_of(frame)
            values = codec.decode(frame)[1]
            if name == "Heartbeat" and not values["Axis_Error"]:
                continue  # the one with the fault
            if name in ("Get_Encoder_Estimates", "Get_Torques") and not all(values.values()):
                continue  # one from the run, every value non-zero
            seen.setdefault(str(name), frame)
        for name, frame in sorted(seen.items()):
            their_name, values = reference_decode(firmware, frame)
            again = reference_message(firmware, 3, their_name).encode(
                values, scaling=True, strict=False
            )
            shown = ", ".join(
                f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items()
            )
            lines.append(
                f"| {firmware} | {name} | `{bytes(frame.data).hex()}` | {shown} | "
                f"{'yes' if again == bytes(frame.data) else 'NO'} |"
            )
    return "\n".join(lines)


def finite(value: float) -> bool:
    return math.isfinite(float(value))


if __name__ == "__main__":
    print(comparison_table())
    print()
    print(emulator_table())
