"""DBC round trips, ODrive byte-exact frames, and a fuzz test of every decoder."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import DecodeError, DriveError
from drivers.odrive_cansimple import AxisState, ControlMode, InputMode, ODriveCodec
from drivers.pme1r import PME1RCodec, PME1RRequest
from sim.emulator import ControlCodec

CODECS = [PME1RCodec(1), PME1RCodec(15), ODriveCodec(3), ODriveCodec(63), ControlCodec()]


def _typical(signal) -> float | int:
    """A value inside the signal's range, on its scaling grid."""
    low, high = signal.minimum, signal.maximum
    value = low + 0.37 * (high - low)
    if signal.is_float:
        return float(struct.unpack("<f", struct.pack("<f", value))[0])
    raw = round((value - signal.offset) / signal.scale)
    return raw * signal.scale + signal.offset if signal.scale != 1 else int(raw)


@pytest.mark.parametrize(
    "codec", CODECS, ids=lambda c: f"{c.database.messages[0].name}+{c.node_offset}"
)
def test_every_frame_round_trips(codec) -> None:
    for message in codec.database.messages:
        values = {signal.name: _typical(signal) for signal in message.signals}
        frame = codec.encode(message.name, values)
        assert codec.owns(frame)
        name, decoded = codec.decode(frame)
        assert name == message.name
        for key, value in values.items():
            assert decoded[key] == pytest.approx(value, rel=1e-12, abs=1e-12), (message.name, key)


def test_odrive_set_input_torque_is_byte_exact() -> None:
    frame = ODriveCodec(3).set_input_torque(1.5)
    assert frame.arbitration_id == 0x06E and not frame.is_extended_id
    assert bytes(frame.data) == bytes.fromhex("0000c03f00000000")  # DLC 8, as ODrive's DBC


def test_odrive_frames_follow_the_public_layout() -> None:
    codec = ODriveCodec(3)
    state = codec.set_axis_state(AxisState.CLOSED_LOOP_CONTROL)
    assert (state.arbitration_id, bytes(state.data)) == (3 << 5 | 0x07, struct.pack("<II", 8, 0))
    mode = codec.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
    assert (mode.arbitration_id, bytes(mode.data)) == (3 << 5 | 0x0B, struct.pack("<II", 1, 1))
    assert codec.clear_errors().arbitration_id == 3 << 5 | 0x18
    estimates = can.Message(
        arbitration_id=3 << 5 | 0x09, is_extended_id=False, data=struct.pack("<ff", 1.25, -0.5)
    )
    assert codec.decode(estimates) == (
        "Get_Encoder_Estimates",
        {"Pos_Estimate": 1.25, "Vel_Estimate": -0.5},
    )
    heartbeat = can.Message(
        arbitration_id=3 << 5 | 0x01,
        is_extended_id=False,
        data=struct.pack("<IBBBx", 0x01000000, 8, 0, 1),
    )
    name, signals = codec.decode(heartbeat)
    assert (signals["Axis_Error"], signals["Axis_State"], signals["Procedure_Result"]) == (
        0x01000000,
        8,
        0,
    )
    torques = can.Message(
        arbitration_id=3 << 5 | 0x1C, is_extended_id=False, data=struct.pack("<ff", 0.25, 0.125)
    )
    assert codec.decode(torques)[1] == {"Torque_Target": 0.25, "Torque_Estimate": 0.125}


def test_pme1r_frames_have_the_documented_layout() -> None:
    codec = PME1RCodec(2)
    command = codec.command(-2.5, 7)
    assert (command.arbitration_id, bytes(command.data)) == (0x202, struct.pack("<fB", -2.5, 7))
    assert bytes(codec.request(PME1RRequest.ENABLE).data) == b"\x01"
    feedback = codec.encode(
        "PME1R_Feedback", {"Position": -1.5, "Velocity": 12.34, "Counter": 200, "Status": 1}
    )
    assert feedback.arbitration_id == 0x182
    assert bytes(feedback.data) == struct.pack("<ihBB", -150000, 1234, 200, 1)
    assert codec.frame_id("PME1R_Heartbeat") == 0x702 and codec.frame_id("PME1R_Control") == 0x062


def test_out_of_range_and_non_finite_values_are_decode_errors() -> None:
    codec = PME1RCodec(1)
    nan_command = can.Message(
        arbitration_id=0x201, is_extended_id=False, data=struct.pack("<fB", math.nan, 0)
    )
    with pytest.raises(DecodeError, match="non-finite"):
        codec.decode(nan_command)
    assert math.isnan(
        codec.decode(nan_command, check_ranges=False)[1]["Voltage"]
    )  # what the emulator flags
    big = can.Message(arbitration_id=0x201, is_extended_id=False, data=struct.pack("<fB", 11.0, 0))
    with pytest.raises(DecodeError, match="outside"):
        codec.decode(big)
    short = can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x00" * 7)
    with pytest.raises(DecodeError, match="7 data bytes"):
        codec.decode(short)


def test_a_range_s_edges_pass_and_the_next_float_beyond_them_does_not() -> None:
    codec = PME1RCodec(1)

    def command(voltage: float) -> can.Message:
        return can.Message(
            arbitration_id=0x201, is_extended_id=False, data=struct.pack("<fB", voltage, 0)
        )

    edge = 10.0  # PME1R_Command.Voltage: [-10, 10] V
    beyond = struct.unpack(
        "<f", struct.pack("<I", struct.unpack("<I", struct.pack("<f", edge))[0] + 1)
    )[0]
    assert codec.decode(command(edge))[1]["Voltage"] == edge
    assert codec.decode(command(-edge))[1]["Voltage"] == -edge
    for value in (beyond, -beyond):
        with pytest.raises(DecodeError, match=r"Voltage: .* outside \[-10, 10\]"):
            codec.decode(command(value))
    for value in (math.inf, -math.inf):
        with pytest.raises(DecodeError, match="Voltage: non-finite"):
            codec.decode(command(value))


@pytest.mark.parametrize(
    "codec", CODECS, ids=lambda c: f"{c.database.messages[0].name}+{c.node_offset}"
)
def test_a_strict_encode_is_cantools_strict_encode_byte_for_byte_and_error_for_error(codec) -> None:
    """The codec checks in-range values itself and skips cantools' checks only for them: every
    other input (edges, the slack cantools allows, out of range, NaN, a missing or an unknown
    signal, a non-number) goes through cantools' strict encode, so its outcome is cantools'."""
    for message in codec.database.messages:
        typical = {signal.name: _typical(signal) for signal in message.signals}
        cases = [typical, {**typical, "Unknown": 1}]
        for signal in message.signals:
            cases.append({k: v for k, v in typical.items() if k != signal.name})
            slack = abs(signal.conversion.scale) * 1e-7  # inside cantools' tolerance
            for value in (
                signal.minimum,
                signal.maximum,
                None if signal.maximum is None else signal.maximum + slack,
                None if signal.maximum is None else signal.maximum + 1,
                None if signal.minimum is None else signal.minimum - 1,
                math.nan,
                math.inf,
                "text",
            ):
                if value is not None:
                    cases.append({**typical, signal.name: value})
        for values in cases:
            try:
                expected: bytes | str = message.encode(dict(values), scaling=True, strict=True)
            except Exception as error:
                expected = f"{type(error).__name__}: {error}"
            try:
                got: bytes | str = bytes(codec.encode(message.name, values).data)
            except DriveError as error:
                got = str(error)
            except Exception as error:
                got = f"{type(error).__name__}: {error}"
            if isinstance(expected, bytes):
                assert got == expected, (message.name, values)
            else:
                # the codec words a cantools error as "encode <message>: <cantools' words>"
                assert isinstance(got, str) and expected.split(": ", 1)[-1] in got, (
                    message.name,
                    values,
                    got,
                    expected,
                )


def test_sim_control_ids_cannot_collide_with_drive_ids() -> None:
    control = ControlCodec()
    assert all(message.is_extended_frame for message in control.database.messages)
    drive_ids = {c.frame_id(m.name) for c in CODECS[:4] for m in c.database.messages}
    assert max(drive_ids) <= 0x7FF


@settings(max_examples=400, deadline=None)
@given(
    codec_index=st.integers(0, len(CODECS) - 1),
    arbitration_id=st.one_of(
        st.integers(0, 0x7FF), st.sampled_from([0x181, 0x201, 0x701, 0x61, 0x61, 0x69, 0x6E, 0x61])
    ),
    extended=st.booleans(),
    remote=st.booleans(),
    data=st.binary(min_size=0, max_size=8),
)
def test_fuzz_every_decoder_decodes_or_raises_decode_error(
    codec_index, arbitration_id, extended, remote, data
) -> None:
    codec = CODECS[codec_index]
    if extended:
        arbitration_id = (
            0x1F5E1000 | (arbitration_id & 1) if arbitration_id % 3 == 0 else arbitration_id << 18
        )
    frame = can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=extended,
        is_remote_frame=remote,
        data=b"" if remote else data,
        dlc=len(data),
    )
    try:
        name, signals = codec.decode(frame)
    except DecodeError:
        return
    assert all(math.isfinite(float(value)) for value in signals.values()), (name, signals)


def test_a_dbc_file_is_parsed_once_per_content(tmp_path) -> None:
    """Codecs of one file share its parsed database (32 drives, or every log of a batch, parse it
    once); a file that changed is parsed again; a missing one is a DriveError naming it."""
    from drivers.dbc import DbcCodec

    source = Path(__file__).parent.parent / "drivers" / "pme1r.dbc"
    copy = tmp_path / "drive.dbc"
    copy.write_text(source.read_text())
    first, second = DbcCodec(copy, 1), DbcCodec(copy, 2)
    assert first.database is second.database
    assert first.frame_id("PME1R_Command") != second.frame_id("PME1R_Command")
    copy.write_text(source.read_text().replace("PME1R_Command", "PME1R_Order"))
    changed = DbcCodec(copy, 1)
    assert changed.database is not first.database and "PME1R_Order" in changed.lengths
    with pytest.raises(DriveError, match=r"missing\.dbc"):
        DbcCodec(tmp_path / "missing.dbc")


_ODD_LAYOUTS = """VERSION ""
BU_: N
BO_ 100 Odd: 8 N
 SG_ Twelve : 3|12@1- (0.5,-10) [-1034|1013.5] "" N
 SG_ Flag : 15|1@1+ (1,0) [0|1] "" N
 SG_ Wide : 16|40@1+ (1,0) [0|1099511627775] "" N
 SG_ Last : 56|8@1- (2,1) [-255|255] "" N
BO_ 101 Mixed: 8 N
 SG_ Little : 0|16@1+ (1,0) [0|65535] "" N
 SG_ Big : 23|16@0+ (1,0) [0|65535] "" N
BO_ 102 Doubled: 8 N
 SG_ Value : 0|64@1- (1,0) [0|0] "" N
SIG_VALTYPE_ 102 Value : 2;
"""


def test_a_little_endian_decode_is_cantools_decode_value_for_value_and_type(tmp_path) -> None:
    """The codec's unpacking of little-endian messages (on every sample's path) is cantools' decode
    for every message of every DBC shipped, and of odd layouts (unaligned, 40-bit, signed, scaled,
    a double); a message with a big-endian signal is left to cantools."""
    import random

    from drivers.dbc import DbcCodec

    odd = tmp_path / "odd.dbc"
    odd.write_text(_ODD_LAYOUTS)
    root = Path(__file__).parent.parent
    files = sorted((root / "drivers").glob("*.dbc")) + sorted((root / "sim").glob("*.dbc")) + [odd]
    rng = random.Random(20261224)
    fast = 0
    for path in files:
        codec = DbcCodec(path)
        for message in codec.database.messages:
            fast += message.name in codec._layouts
            payloads = [bytes(message.length), b"\xff" * message.length]
            payloads += [rng.randbytes(message.length) for _ in range(300)]
            if message.length >= 4:  # a float's NaN and infinities
                payloads += [b"\x00\x00\xc0\x7f".ljust(message.length, b"\x01")]
                payloads += [b"\x00\x00\x80\xff".ljust(message.length, b"\x02")]
            for data in payloads:
                frame = can.Message(
                    arbitration_id=message.frame_id,
                    data=data,
                    is_extended_id=message.is_extended_frame,
                )
                _, ours = codec.decode(frame, check_ranges=False)
                theirs = message.decode(data, decode_choices=False, scaling=True)
                assert list(ours) == list(theirs), (path.name, message.name)
                for name, value in theirs.items():
                    mine = ours[name]
                    assert type(mine) is type(value), (path.name, message.name, name)
                    assert mine == value or (math.isnan(mine) and math.isnan(value)), (
                        path.name,
                        message.name,
                        name,
                        data.hex(),
                    )
    odd_codec = DbcCodec(odd)
    assert {"Odd", "Doubled"} <= odd_codec._layouts.keys() and "Mixed" not in odd_codec._layouts
    assert fast >= 20  # the shipped DBCs' messages take the unpacking, not cantools
