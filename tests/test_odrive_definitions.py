"""drivers/odrive*.dbc and the error bits checked against ODrive's own definitions (not written here):
the CANSimple DBCs for firmware 0.6.10 and 0.5.6 that odrive-can ships, and the odrive package's enums.

Every frame the driver sends and the emulator sends is byte-compared with ODrive's encoding of the
same values; every frame a host using ODrive's DBC sends is accepted by the emulator and the codec.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
import yaml
from odrive_can.odrive import ODriveCAN

from drivers.odrive_cansimple import (
    AxisState,
    ControlMode,
    InputMode,
    ODriveAxisError05,
    ODriveCodec,
    ODriveError,
    name_errors,
)
from pieso_hil.config import RunConfig
from pieso_hil.offline.replay import replay_log
from tests.emulator_helpers import emulator_on, unique_channel, wait_until
from tests.odrive_reference import (
    ENUMS,
    comparison_table,
    driver_commands,
    driver_requests,
    reference,
    reference_decode,
    reference_encode,
    reference_message,
)
from tests.odrive_sim import NODE_ID, odrive_emulator, simulated_run

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

FIRMWARES = ("0.6", "0.5")


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_every_message_has_odrives_id_length_and_signal_layout(firmware: str) -> None:
    for node_id in (0, 3, 7):
        codec = ODriveCodec(node_id, firmware)
        for message in codec.database.messages:
            theirs = reference_message(firmware, node_id, message.name)
            assert codec.frame_id(message.name) == theirs.frame_id, (
                firmware,
                message.name,
                node_id,
            )
            assert message.length == theirs.length, (firmware, message.name)
            assert {s.name for s in message.signals} == {s.name for s in theirs.signals}, (
                firmware,
                message.name,
            )
            for signal in message.signals:
                other = theirs.get_signal_by_name(signal.name)
                layout = (
                    signal.start,
                    signal.length,
                    signal.byte_order,
                    signal.is_float,
                    signal.scale,
                    signal.offset,
                )
                assert layout == (
                    other.start,
                    other.length,
                    other.byte_order,
                    other.is_float,
                    other.scale,
                    other.offset,
                )
                if not signal.is_float:
                    assert signal.is_signed == other.is_signed, (
                        firmware,
                        message.name,
                        signal.name,
                    )


def test_the_heartbeats_differ_by_firmware_as_odrives_dbcs_say() -> None:
    flag = reference_message("0.6", 0, "Heartbeat").get_signal_by_name("Trajectory_Done_Flag")
    assert (flag.start, flag.length) == (48, 1)
    names_05 = [s.name for s in reference_message("0.5", 0, "Heartbeat").signals]
    assert "Procedure_Result" not in names_05 and "Controller_Error_Flag" in names_05
    assert "Get_Version" not in {m.name.split("_", 1)[1] for m in reference("0.5").messages}
    assert "Get_Torques" not in {m.name.split("_", 1)[1] for m in reference("0.5").messages}


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_every_command_the_driver_sends_is_byte_equal_to_odrives_encoding(firmware: str) -> None:
    rows = driver_commands(firmware)
    assert {name for name, _, _ in rows} == {
        m.name for m in ODriveCodec(NODE_ID, firmware).database.messages if m.senders == ["Host"]
    }
    for name, frame, signals in rows:
        theirs = reference_encode(firmware, NODE_ID, name, signals)
        assert (frame.arbitration_id, frame.dlc, bytes(frame.data)) == (
            theirs.arbitration_id,
            theirs.dlc,
            bytes(theirs.data),
        ), name
    assert "| NO |" not in comparison_table()


def test_every_request_the_driver_sends_has_odrives_id_and_dlc() -> None:
    for name, frame in driver_requests():  # node 3
        theirs = reference_message("0.6", 3, name)
        assert frame.is_remote_frame and not frame.is_extended_id
        assert (frame.arbitration_id, frame.dlc) == (theirs.frame_id, theirs.length), name


def _emulator_frames(firmware: str) -> list[can.Message]:
    """What the emulated ODrive sends over a short run, a latched fault and a version request."""
    run = simulated_run(1.0, firmware=firmware, tail_s=0.3)
    emulator, bus = run.emulator, run.emulator.bus
    emulator.set_fault("drive_fault", 1.0)
    now = emulator._now
    requests = [
        (now, ODriveCodec(NODE_ID, firmware).request(name)) for name in ("Get_Encoder_Estimates",)
    ]
    if firmware == "0.6":
        requests += [
            (now, ODriveCodec(NODE_ID).request(name)) for name in ("Get_Version", "Get_Torques")
        ]
    emulator.step(now + 0.3, requests)
    return [frame for frame in bus.sent if not frame.is_extended_id]  # type: ignore[attr-defined]


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_every_frame_the_emulator_sends_is_odrives_frame(firmware: str) -> None:
    codec = ODriveCodec(NODE_ID, firmware)
    frames = _emulator_frames(firmware)
    names = set()
    faults = set()
    for frame in frames:
        name, ours = codec.decode(frame)
        their_name, theirs = reference_decode(firmware, frame)
        assert their_name == name
        assert ours == pytest.approx(theirs, abs=0.0)
        message = reference_message(firmware, NODE_ID, name)
        assert frame.dlc == len(frame.data) == message.length, name
        assert message.encode(theirs, scaling=True, strict=False) == bytes(frame.data), name
        names.add(name)
        if name == "Heartbeat":
            faults.add(int(ours["Axis_Error"]))
    expected = {"Heartbeat", "Get_Encoder_Estimates"} | (
        {"Get_Torques", "Get_Version"} if firmware == "0.6" else set()
    )
    assert names == expected
    drv_fault = ODriveError.DRV_FAULT if firmware == "0.6" else ODriveAxisError05.MOTOR_FAILED
    assert faults == {0, int(drv_fault)}


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_frames_of_hosts_using_odrives_dbc_or_its_4_byte_example_are_accepted(
    firmware: str,
) -> None:
    codec = ODriveCodec(NODE_ID, firmware)
    host = [
        reference_encode(
            firmware, NODE_ID, "Set_Controller_Mode", {"Control_Mode": 1, "Input_Mode": 1}
        ),
        reference_encode(firmware, NODE_ID, "Set_Axis_State", {"Axis_Requested_State": 8}),
        reference_encode(firmware, NODE_ID, "Set_Input_Torque", {"Input_Torque": 0.03125}),
        # ODrive's own can_simple example: struct.pack('<I', 8), 4 bytes
        can.Message(
            arbitration_id=NODE_ID << 5 | 0x07, is_extended_id=False, data=struct.pack("<I", 8)
        ),
        can.Message(
            arbitration_id=NODE_ID << 5 | 0x0E, is_extended_id=False, data=struct.pack("<f", 0.0625)
        ),
        reference_encode(
            firmware, NODE_ID, "Set_Limits", {"Velocity_Limit": 5.0, "Current_Limit": 8.0}
        ),
        can.Message(
            arbitration_id=NODE_ID << 5 | 0x18, is_extended_id=False, data=b""
        ),  # 0.5's Clear_Errors
    ]
    for frame in host:
        assert (
            codec.decode(frame)[0] == reference_decode(firmware, frame)[0]
            if frame.dlc == 8
            else codec.decode(frame)
        )
    emulator, _ = odrive_emulator(firmware)
    emulator.step(0.05, [(0.01 * (i + 1) / len(host), frame) for i, frame in enumerate(host)])
    stats = emulator.stats
    assert stats.rejected_frames == 0 and stats.enabled
    assert (stats.commands_received, stats.commands_flagged, stats.last_command) == (2, 0, 0.0625)
    assert (emulator._personality.vel_limit, emulator._personality.current_lim) == (5.0, 8.0)


def test_axis_error_bits_are_odrives_for_each_firmware() -> None:
    theirs_06 = {m.name: m.value for m in ENUMS.ODriveError if m.value}
    ours_06 = {m.name: m.value for m in ODriveError}
    assert ours_06 == theirs_06  # 0.6.11's enum: 0.6.10's DBC and REQUESTED_CURRENT_TOO_HIGH
    dbc_06 = reference_message("0.6", 0, "Heartbeat").get_signal_by_name("Axis_Error").choices
    assert {str(name): int(value) for value, name in dbc_06.items() if value}.items() <= (
        ours_06.items()
    )
    dbc_05 = reference_message("0.5", 0, "Heartbeat").get_signal_by_name("Axis_Error").choices
    ours_05 = {m.name: m.value for m in ODriveAxisError05}
    # 0.5.6's DBC and the odrive package's legacy AxisError (earlier 0.5 releases had more bits)
    legacy = {m.name: m.value for m in ENUMS.AxisError if m.value}
    assert {str(name): int(value) for value, name in dbc_05.items() if value} | legacy == ours_05
    assert name_errors(0x01000000, "0.6") == "0x1000000 (WATCHDOG_TIMER_EXPIRED)"
    assert name_errors(0x800, "0.5") == "0x800 (WATCHDOG_TIMER_EXPIRED)"


def test_states_and_modes_are_odrives() -> None:
    for ours, theirs in (
        (AxisState, ENUMS.AxisState),
        (ControlMode, ENUMS.ControlMode),
        (InputMode, ENUMS.InputMode),
    ):
        for member in ours:
            assert theirs[member.name].value == member.value, (ours.__name__, member.name)


async def _until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    """Poll ``predicate`` on the host's event loop; AssertionError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)  # polling interval of a bounded wait


def test_odrive_cans_own_client_drives_the_emulator_and_its_log_replays(tmp_path: Path) -> None:
    """odrive-can's ODriveCAN (a host no one here wrote: ODrive's 0.6.10 DBC, RTR requests without
    a DLC) enables the emulated ODrive on a virtual bus, sets its limits, reads the estimates and
    the version, steps the torque and sets IDLE; a python-can Logger beside it records the bus as
    a sniffer does, and that log replays: every command counted, its RTR requests as requests."""
    channel = unique_channel("odrive-can")
    steps = 150
    with emulator_on(channel, protocol="odrive", node_id=NODE_ID) as emulator:
        bus = can.Bus(interface="virtual", channel=channel)
        sniffer = can.Bus(interface="virtual", channel=channel)
        logger = can.Logger(str(tmp_path / "odrive_can.log"))
        notifier = can.Notifier(sniffer, [logger])
        answers: dict[str, dict] = {}

        async def host() -> None:
            client = ODriveCAN(axis_id=NODE_ID, can_bus=bus)
            await asyncio.wait_for(client.start(), 10.0)  # its first heartbeat
            try:
                client.set_limits(5.0, 8.0)
                client.set_controller_mode("TORQUE_CONTROL", "PASSTHROUGH")
                client.set_input_torque(0.0)
                client.set_axis_state_no_wait("CLOSED_LOOP_CONTROL")
                await _until(
                    lambda: client.axis_state == "CLOSED_LOOP_CONTROL", 10.0, "closed loop"
                )
                client.check_errors()  # Axis_Error decodes as NONE by ODrive's DBC
                # Get_Version first: odrive-can takes any frame with the requested id as the
                # answer, so a cyclic estimate arriving late would answer a request after it
                answers["version"] = await asyncio.wait_for(client._request("Get_Version"), 5)
                answers["estimates"] = await asyncio.wait_for(client.get_encoder_estimates(), 5)
                for k in range(steps):
                    client.set_input_torque(0.03 if (k // 50) % 2 == 0 else -0.03)
                    await asyncio.sleep(0.01)  # the host's 100 Hz pacing
            finally:
                client.stop()  # IDLE, and joins its reader thread

        try:
            asyncio.run(host())
            wait_until(lambda: not emulator.stats.enabled, 5.0, what="IDLE")
        finally:
            notifier.stop()
            logger.stop()
            sniffer.shutdown()
            bus.shutdown()
        stats = emulator.stats
        personality = emulator._personality
    assert stats.rejected_frames == 0 and stats.commands_flagged == 0
    # every torque taken, the 0 before the enable counted and ignored (the axis was IDLE)
    assert (stats.commands_received, stats.commands_ignored) == (steps + 1, 1)
    assert stats.last_command == pytest.approx(0.03)
    assert (personality.vel_limit, personality.current_lim) == (5.0, 8.0)
    assert set(answers["estimates"]) == {"Pos_Estimate", "Vel_Estimate"}
    version = answers["version"]
    assert (version["Fw_Version_Major"], version["Fw_Version_Minor"]) == (0, 6)

    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    document["drive"]["node_id"] = NODE_ID
    result = replay_log(tmp_path / "odrive_can.log", RunConfig.model_validate(document))
    counts = result.counts
    assert counts.damaged == 0 and counts.requests == 2, counts.errors
    assert counts.command_frames == steps + 1
    assert len(result.segments) == 1 and counts.processed > steps // 2
