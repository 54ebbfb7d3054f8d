"""Acceptance of the ODrive driver the way a user's ODrive meets it: every Axis_Error bit ODrive's
``odrive`` package names (0.6.11; 0.5's legacy AxisError), an axis configured for 29-bit ids."""

from __future__ import annotations

import struct

import can
import pytest

from drivers.base import Lifecycle
from drivers.errors import DriveError
from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import name_errors
from tests.emulator_helpers import unique_channel
from tests.odrive_reference import ENUMS, reference_message

NODE_ID = 3


def test_every_axis_error_bit_odrive_names_is_named_so() -> None:
    """A 0.6.11 drive's REQUESTED_CURRENT_TOO_HIGH, a 0.5.1 drive's DC_BUS_UNDER_VOLTAGE: by name."""
    for member in ENUMS.ODriveError:
        if member.value:
            assert name_errors(member.value, "0.6") == f"0x{member.value:x} ({member.name})"
    dbc_05 = reference_message("0.5", 0, "Heartbeat").get_signal_by_name("Axis_Error").choices
    named_05 = {int(value): str(name) for value, name in dbc_05.items() if value}
    named_05 |= {member.value: str(member.name) for member in ENUMS.AxisError if member.value}
    for value, name in named_05.items():
        assert name_errors(value, "0.5") == f"0x{value:x} ({name})"


@pytest.mark.parametrize("firmware", ["auto", "0.6"])
def test_an_odrive_on_29_bit_ids_is_refused_naming_the_setting(firmware: str) -> None:
    """ODrive's axis CAN config ``is_extended``: its frames carry the node's ids on 29 bits."""
    channel = unique_channel("odrive-ext")
    bus = can.Bus(interface="virtual", channel=channel)
    odrive = can.Bus(interface="virtual", channel=channel)
    try:
        heartbeat = struct.pack("<IBBBB", 0, 1, 0, 1, 0)  # no error, IDLE
        for _ in range(3):
            odrive.send(
                can.Message(arbitration_id=NODE_ID << 5 | 0x01, is_extended_id=True, data=heartbeat)
            )
        drive = ODriveDrive(
            bus=bus, node_id=NODE_ID, input_limit=0.2, firmware=firmware, activate_timeout=0.3
        )
        with pytest.raises(DriveError) as error:
            drive.configure()
            drive.activate()
        message = str(error.value)
        assert "\n" not in message
        assert "node 3 sends on 29-bit (extended) ids" in message
        assert "is_extended" in message
        assert drive.state in (Lifecycle.CLOSED, Lifecycle.INACTIVE)
        drive.close()
    finally:
        odrive.shutdown()
        bus.shutdown()


def test_the_emulated_0_6_odrive_answers_get_error_as_odrives_dbc_defines_it() -> None:
    """A 0.6 host (ODrive's GUI-less tools, ros_odrive) asks Get_Error by RTR after a fault."""
    from drivers.odrive_cansimple import ODriveCodec, ODriveError
    from tests.odrive_reference import reference_decode
    from tests.odrive_sim import NODE_ID as SIM_NODE
    from tests.odrive_sim import odrive_emulator

    emulator, bus = odrive_emulator("0.6")
    emulator.set_fault("drive_fault", 1.0)
    request = can.Message(
        arbitration_id=SIM_NODE << 5 | 0x03, is_extended_id=False, is_remote_frame=True, dlc=8
    )
    emulator.step(0.3, [(0.2, request)])
    answers = [f for f in bus.sent if not f.is_extended_id and f.arbitration_id & 0x1F == 0x03]
    assert len(answers) == 1 and answers[0].dlc == 8
    name, values = reference_decode("0.6", answers[0])
    assert name == "Get_Error"
    assert values == {
        "Active_Errors": ODriveError.DRV_FAULT,
        "Disarm_Reason": ODriveError.DRV_FAULT,
    }
    again = reference_message("0.6", SIM_NODE, "Get_Error").encode(values, scaling=True)
    assert again == bytes(answers[0].data)
    assert ODriveCodec(SIM_NODE, "0.6").decode(answers[0]) == ("Get_Error", values)
