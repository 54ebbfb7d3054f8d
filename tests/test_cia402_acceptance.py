"""Acceptance of the CiA 402 driver and personality the way another vendor's drive meets them.

A drive left enabled by another host, a drive whose 0x6061 follows 0x6060 a read later, a
vendor's EMCY with its manufacturer bytes, a target torque written by SDO, and an independent
canopen master (``canopen.Network``) as the other end.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

import can
import canopen
import pytest

from drivers.base import Lifecycle
from drivers.cia402 import Cia402Drive
from drivers.cia402_options import Cia402Options
from drivers.cia402_profile import EDS_PATH, Cia402State
from drivers.errors import ConfigureError
from sim.emulator import Emulator
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel, wait_until

NODE = 5
TICK = 0.01
#: this shared machine can stall the emulator's thread (tests/test_cia402.py's TOLERANT)
TOLERANT = {"heartbeat_timeout_s": 2.0}


def _drive(channel: str, **options: object) -> Cia402Drive:
    return Cia402Drive(
        {"interface": "virtual", "channel": channel},
        node_id=NODE,
        input_limit=0.5,
        options=Cia402Options(**{**TOLERANT, **options}),  # type: ignore[arg-type]
    )


@pytest.fixture
def channel() -> str:
    return unique_channel("cia402-acc")


@pytest.fixture
def emulator(channel: str) -> Iterator[Emulator]:
    with emulator_on(channel, protocol="cia402", node_id=NODE) as emulator:
        yield emulator


@pytest.fixture
def master(emulator: Emulator, channel: str) -> Iterator[canopen.RemoteNode]:
    """Another host: an independent canopen master (its own notifier thread), node pre-operational."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = network.add_node(NODE, str(EDS_PATH))
    wait_until(lambda: emulator._personality._booted, 5.0, what="the boot-up")
    try:
        yield node
    finally:
        network.disconnect()


def _downloads(frames: list[can.Message]) -> list[tuple[int, int]]:
    """(index, value) of each SDO download request (expedited) to the node, in order."""
    return [
        (int.from_bytes(f.data[1:3], "little"), int.from_bytes(f.data[4:8], "little"))
        for f in frames
        if f.arbitration_id == 0x600 + NODE and f.data[0] & 0xE0 == 0x20
    ]


@pytest.mark.parametrize(
    ("left_by", "left_in"),
    [
        ((0x06, 0x07, 0x0F), Cia402State.OPERATION_ENABLED),
        ((0x06, 0x07, 0x0F, 0x02), Cia402State.QUICK_STOP_ACTIVE),
    ],
)
def test_a_drive_left_enabled_is_disabled_before_configure_changes_it(
    emulator: Emulator,
    master: canopen.RemoteNode,
    channel: str,
    left_by: tuple[int, ...],
    left_in: Cia402State,
) -> None:
    """Another host (or a run that died) left the drive enabled, holding a torque: configure
    stops it by SDO before it writes the mode or the mapping, and activate walks from there."""
    master.sdo[0x6060].raw = 10
    for controlword in left_by:
        master.sdo[0x6040].raw = controlword
    master.sdo[0x6071].raw = 100  # 100 per mille of 0.2 Nm, by SDO as a drive's own tool does
    machine = emulator._personality.machine
    assert machine.state is left_in
    if left_in is Cia402State.OPERATION_ENABLED:
        assert emulator.stats.applied_input == pytest.approx(0.02)  # the motor is under torque
    with _drive(channel) as drive, sniffer(channel) as wire:
        drive.configure()
        downloads = _downloads(drain(wire))
        assert machine.state is Cia402State.SWITCH_ON_DISABLED
        assert not emulator.stats.enabled and emulator.stats.applied_input == 0.0
        indices = [index for index, _ in downloads]
        first_change = min(
            i for i, index in enumerate(indices) if index == 0x6060 or 0x1400 <= index <= 0x1BFF
        )
        stops = [(0x6040, 0x02), (0x6040, 0x00)]
        if left_in is Cia402State.QUICK_STOP_ACTIVE:
            stops = stops[1:]  # quick stop active: disable voltage (transition 12) only
        assert downloads[: len(stops)] == stops and len(stops) <= first_change
        assert machine.transitions[-1] == (
            Cia402State.QUICK_STOP_ACTIVE.value,
            Cia402State.SWITCH_ON_DISABLED.value,
        )
        drive.read()
        drive.activate()
        assert drive.state is Lifecycle.ACTIVE
        assert machine.transitions[-3:] == [
            ("switch on disabled", "ready to switch on"),
            ("ready to switch on", "switched on"),
            ("switched on", "operation enabled"),
        ]


def test_a_drive_in_switch_on_disabled_gets_no_controlword_at_configure(
    emulator: Emulator, channel: str
) -> None:
    with _drive(channel) as drive, sniffer(channel) as wire:
        drive.configure()
        assert 0x6040 not in [index for index, _ in _downloads(drain(wire))]
        assert emulator._personality.machine.transitions == []


def test_a_mode_display_that_follows_a_read_later_is_waited_for(
    emulator: Emulator, channel: str
) -> None:
    """A drive that switches its mode in its own cycle: 0x6061 shows the old mode for two reads."""
    personality = emulator._personality
    callbacks = personality.node._read_callbacks
    served = callbacks[0]
    stale = {"reads": 2}

    def lagging(index: int, subindex: int, od: object) -> int | None:
        if index == 0x6061 and stale["reads"]:
            stale["reads"] -= 1
            return 0
        return served(index=index, subindex=subindex, od=od)

    callbacks[0] = lagging
    with _drive(channel) as drive:
        drive.configure()
        assert drive.mode == 10 and stale["reads"] == 0


def test_a_mode_display_that_never_follows_is_one_line(emulator: Emulator, channel: str) -> None:
    personality = emulator._personality
    callbacks = personality.node._read_callbacks
    served = callbacks[0]

    def stuck(index: int, subindex: int, od: object) -> int | None:
        return 0 if index == 0x6061 else served(index=index, subindex=subindex, od=od)

    callbacks[0] = stuck
    with _drive(channel) as drive, pytest.raises(ConfigureError) as error:
        drive.configure()
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith("configure: 0x6061 modes of operation display is 0 ")
    assert "after writing 10 to 0x6060" in message
    assert emulator.stats.commands_received == 0


def _active(drive: Cia402Drive) -> None:
    drive.configure()
    drive.read()
    drive.activate()


def test_a_vendors_emcy_names_its_register_and_manufacturer_bytes(
    emulator: Emulator, channel: str
) -> None:
    """Elmo and others send 0xFF00 (device specific) with their own code in the manufacturer bytes."""
    with _drive(channel) as drive, sniffer(channel) as wire:
        _active(drive)
        wire.send(
            can.Message(
                arbitration_id=0x80 + NODE,
                is_extended_id=False,
                data=struct.pack("<HB", 0xFF00, 0x81) + bytes([0x56, 0x00, 0x12, 0x34, 0x00]),
            )
        )

        def faulted() -> bool:
            drive.read()
            if drive.state is Lifecycle.ACTIVE:
                drive.command(0.0)
            return drive.state is Lifecycle.FAULT

        wait_until(faulted, 5.0, poll=TICK, what="the drive to fault")
        assert drive.read().drive_fault == 0xFF00
        assert drive.last_error == (
            "drive fault: EMCY 0xFF00 (Device Specific), error register 0x81, "
            "manufacturer bytes 56 00 12 34 00"
        )
