"""The ODrive as it ships: firmware detection, 0.5's heartbeat, Set_Limits at configure, the torque-mode
velocity limiter and overspeed error in the emulator, Get_Torques as the observer's input, the
config's refusal, and clear-faults."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import can
import pytest
import yaml

from drivers.base import DriveError, Lifecycle
from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import ODriveAxisError05, ODriveCodec, ODriveError, name_errors
from pieso_hil.config import RunConfig
from pieso_hil.offline.replay import replay_log
from pieso_hil.runtime.clear_faults import clear_drive_faults
from tests.emulator_helpers import emulator_on, unique_channel, wait_until
from tests.odrive_sim import (
    NODE_ID,
    first_fault_heartbeat,
    overspeed_run,
    simulated_run,
    write_log,
)
from tests.test_remote import emulator_process, remote_server

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TWO_PI = 2.0 * math.pi


def _bus(channel: str) -> dict:
    return {"interface": "virtual", "channel": channel}


def _run_config(channel: str = "unused", **drive: object) -> RunConfig:
    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    document["bus"] = _bus(channel)
    document["drive"].update({"node_id": NODE_ID, **drive})
    return RunConfig.model_validate(document)


# --- frames and firmware -----------------------------------------------------------------------
def test_a_heartbeat_with_other_bits_in_byte_6_decodes_on_0_6() -> None:
    """Trajectory_Done_Flag is bit 48 alone: the rest of byte 6 (and byte 7) is not ours to refuse."""
    frame = can.Message(
        arbitration_id=NODE_ID << 5 | 1,
        is_extended_id=False,
        data=struct.pack("<IBBBB", 0, 8, 0, 0xFF, 0xA5),
    )
    name, signals = ODriveCodec(NODE_ID).decode(frame)
    assert (name, signals["Axis_State"], signals["Trajectory_Done_Flag"]) == ("Heartbeat", 8, 1)


def test_what_a_0_5_heartbeat_decodes_to() -> None:
    """0.5's heartbeat: Axis_Error, Axis_State, then one flag per byte (motor, encoder, controller)
    and Trajectory_Done at bit 63; read with 0.6's layout the flags would be Procedure_Result."""
    data = struct.pack("<IBBBB", int(ODriveAxisError05.CONTROLLER_FAILED), 1, 0, 0, 0x01 | 0x80)
    frame = can.Message(arbitration_id=NODE_ID << 5 | 1, is_extended_id=False, data=data)
    _, on_05 = ODriveCodec(NODE_ID, "0.5").decode(frame)
    assert on_05 == {
        "Axis_Error": 0x200,
        "Axis_State": 1,
        "Motor_Error_Flag": 0,
        "Encoder_Error_Flag": 0,
        "Controller_Error_Flag": 1,
        "Trajectory_Done_Flag": 1,
    }
    _, on_06 = ODriveCodec(NODE_ID, "0.6").decode(frame)
    assert (
        on_06["Procedure_Result"] == 0 and on_06["Trajectory_Done_Flag"] == 0
    )  # 0.6's reading: wrong names


@pytest.mark.parametrize(("firmware", "version"), [("0.6", (0, 6, 10)), ("0.5", None)])
def test_the_firmware_is_detected_at_configure(
    firmware: str, version: tuple[int, int, int] | None
) -> None:
    channel = unique_channel("fw")
    with emulator_on(channel, protocol="odrive", node_id=NODE_ID, odrive={"firmware": firmware}):
        drive = ODriveDrive(_bus(channel), node_id=NODE_ID, input_limit=0.2, firmware="auto")
        drive.configure()
        try:
            assert drive.firmware == firmware and drive.state is Lifecycle.INACTIVE
            if version is None:
                assert drive.version is None
            else:
                assert drive.version is not None
                assert (
                    tuple(
                        int(drive.version[f"Fw_Version_{k}"])
                        for k in ("Major", "Minor", "Revision")
                    )
                    == version
                )
            drive.activate()  # enables with that firmware's frames (0.5: a 0-byte Clear_Errors, its heartbeat)
            assert drive.state is Lifecycle.ACTIVE
        finally:
            drive.close()


def test_configure_with_no_odrive_on_the_bus_is_one_line() -> None:
    drive = ODriveDrive(
        _bus(unique_channel("none")),
        node_id=NODE_ID,
        input_limit=0.2,
        firmware="auto",
        activate_timeout=0.3,
    )
    with pytest.raises(
        DriveError, match=r"^configure: no ODrive on node 3 answered within 0.3 s"
    ) as error:
        drive.configure()
    assert "\n" not in str(error.value) and drive.state is Lifecycle.CLOSED


# --- limits ------------------------------------------------------------------------------------
def test_the_torque_mode_velocity_limiter_clips_as_odrive_does() -> None:
    """0.05 Nm held with ODrive's defaults (vel_limit 2 turn/s, vel_gain 1/6 Nm/(turn/s)): the torque
    the drive reports (Get_Torques) is min(0.05, (2 - vel) / 6) at every sample, so it is clipped
    above 10.68 rad/s and the speed settles below vel_limit (12.57 rad/s)."""
    run = simulated_run(3.0, constant=True, amplitude=0.05, plant={"velocity_noise": 0.0})
    codec = ODriveCodec(NODE_ID)
    velocity = None
    pairs = []
    for frame in run.frames:
        name = codec.name_of(frame)
        if name == "Get_Encoder_Estimates" and frame.is_rx:
            velocity = codec.decode(frame)[1]["Vel_Estimate"]  # rev/s
        elif name == "Get_Torques" and velocity is not None:
            pairs.append((velocity, codec.decode(frame)[1]["Torque_Target"]))
    enabled = [(v, t) for v, t in pairs if t != 0.0]
    assert len(enabled) >= 250
    for v, target in enabled:
        assert target == pytest.approx(min(0.05, (2.0 - v) / 6.0), abs=1e-6)
    clipped = [v * TWO_PI for v, t in enabled if t < 0.05 - 1e-6]
    assert len(clipped) > 100 and min(clipped) >= 10.68 - 0.01
    assert 10.68 < max(v * TWO_PI for v, _ in enabled) < 4.0 * math.pi  # never reaches vel_limit


def test_the_overspeed_error_on_0_5_at_1_2_vel_limit() -> None:
    """Limiter off, overspeed error on (0.5): beyond 1.2 x 2 turn/s (15.08 rad/s) the drive latches
    CONTROLLER_FAILED (controller error OVERSPEED), flags the controller and goes IDLE."""
    run = overspeed_run("0.5")
    codec = ODriveCodec(NODE_ID, "0.5")
    heartbeats = [codec.decode(f)[1] for f in run.frames if codec.name_of(f) == "Heartbeat"]
    faulted = [h for h in heartbeats if h["Axis_Error"]]
    assert faulted and faulted[0]["Axis_Error"] == ODriveAxisError05.CONTROLLER_FAILED
    assert faulted[0]["Controller_Error_Flag"] == 1 and faulted[0]["Axis_State"] == 1
    estimates = [
        codec.decode(f)[1]["Vel_Estimate"] * TWO_PI
        for f in run.frames
        if codec.name_of(f) == "Get_Encoder_Estimates"
    ]
    assert max(estimates) == pytest.approx(1.2 * 2.0 * TWO_PI, abs=0.3)  # it stops there


def test_the_overspeed_error_on_0_6_is_velocity_limit_violation() -> None:
    """The same on 0.6: Axis_Error VELOCITY_LIMIT_VIOLATION (named so by the driver), axis IDLE."""
    _, fault = ODriveCodec(NODE_ID).decode(first_fault_heartbeat(overspeed_run("0.6"), "0.6"))
    assert (fault["Axis_Error"], fault["Axis_State"]) == (ODriveError.VELOCITY_LIMIT_VIOLATION, 1)
    assert name_errors(int(fault["Axis_Error"]), "0.6") == "0x8000 (VELOCITY_LIMIT_VIOLATION)"


def test_the_run_config_sets_the_limits_or_refuses(cli, tmp_path: Path) -> None:
    drive = ODriveDrive(
        bus=None, bus_config=_bus("x"), input_limit=0.5
    )  # no limits: Set_Limits not sent
    assert drive.velocity_limit is None
    from pieso_hil.runtime.wiring import drive_for

    configured = drive_for(_run_config())
    config = _run_config()
    expected_vel = (
        config.safety.max_velocity + config.safety.max_command / config.drive.vel_gain * TWO_PI
    )
    assert configured.velocity_limit == pytest.approx(expected_vel)
    assert configured.current_limit == pytest.approx(
        config.drive.input_limit / config.drive.torque_constant
    )
    # torque_constant has no default; max_velocity has one (100 rad/s) but may be switched off
    for section, field in (("drive", "torque_constant"), ("safety", "max_velocity")):
        document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
        document[section][field] = None
        (tmp_path / "run.yaml").write_text(yaml.safe_dump(document))
        done = cli("run", str(tmp_path / "run.yaml"), "--out", str(tmp_path / "runs"), timeout=60)
        assert done.returncode == 3 and "Traceback" not in done.stderr
        assert f"{section}.{field}: required with protocol odrive" in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "runs").exists()  # refused before any bus opened


def test_get_torques_keeps_a_clipped_command_from_biasing_the_estimates(tmp_path: Path) -> None:
    """Steps up to 0.05 Nm with ODrive's default limiter: the command is clipped above 10.7 rad/s.
    With the drive's Get_Torques the observer sees the torque applied and d stays within 5 % (as
    without clipping); a host that pairs samples with its own commands (the same log without
    Get_Torques) gets d off by more than half."""
    run = simulated_run(30.0, amplitude=0.05)
    b, d, _ = run.true_parameters
    config = _run_config()
    with_torques = replay_log(write_log(run.frames, tmp_path / "with.log"), config)
    codec = ODriveCodec(NODE_ID)
    without = [f for f in run.frames if codec.name_of(f) != "Get_Torques"]
    commands_only = replay_log(write_log(without, tmp_path / "without.log"), config)
    b1, d1, _ = with_torques.pipeline.identification.observer.theta_hat
    d0 = commands_only.pipeline.identification.observer.theta_hat[1]
    assert abs(d1 - d) / abs(d) < 0.05 and abs(b1 - b) / b < 0.07
    assert abs(d0 - d) / abs(d) > 0.5
    # said in run.json: how many samples the observer took with the drive's reported torque
    processed = with_torques.counts.processed
    assert processed - 2 <= with_torques.counts.drive_reported_input < processed
    assert commands_only.counts.drive_reported_input == 0


# --- latched faults ------------------------------------------------------------------------------
def test_clear_faults_clears_a_latched_watchdog_error() -> None:
    channel = unique_channel("clr")
    with emulator_on(channel, protocol="odrive", node_id=NODE_ID, tolerant=False) as emulator:
        drive = ODriveDrive(_bus(channel), node_id=NODE_ID, input_limit=0.2)
        drive.configure()
        drive.activate()
        drive.command(0.0)  # then nothing: the watchdog latches
        wait_until(lambda: drive.read().drive_fault, 2.0, what="the watchdog error")
        drive.close()
        assert emulator.stats.faults
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            result = clear_drive_faults(
                _run_config(channel, firmware="auto"), timeout_s=2.0, bus=bus
            )
        finally:
            bus.shutdown()
        assert (
            result.before == ODriveError.WATCHDOG_TIMER_EXPIRED
            and result.after == 0
            and result.cleared
        )
        assert result.described_before == "0x1000000 (WATCHDOG_TIMER_EXPIRED)"
        assert emulator.stats.faults == 0 and not emulator.stats.enabled


def test_clear_faults_cli_without_a_drive_is_one_line(cli, tmp_path: Path) -> None:
    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    document["bus"] = _bus(unique_channel("nobody"))
    document["drive"]["activate_timeout_s"] = 0.3
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(document))
    done = cli("clear-faults", str(tmp_path / "run.yaml"), timeout=60)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [
        "pieso-hil: clear-faults: configure: no ODrive on node 0 answered within 0.3 s (no Get_Version answer, "
        "no heartbeat): check the bus, its bitrate and drive.node_id"
    ]


@pytest.mark.parametrize(
    ("firmware", "latched"),
    [("0.6", "0x1000000 (WATCHDOG_TIMER_EXPIRED)"), ("0.5", "0x800 (WATCHDOG_TIMER_EXPIRED)")],
)
def test_clear_faults_cli_clears_a_drive_across_processes(
    cli, tmp_path: Path, firmware: str, latched: str
) -> None:
    """pieso-sim's ODrive in its own process (python-can-remote): a host enables it and goes
    silent, the watchdog latches; `pieso-hil clear-faults` (firmware auto) names the error in the
    drive's firmware's names, clears it and exits 0; run again, it finds nothing to clear."""
    with remote_server(tmp_path) as address:
        bus = {"interface": "remote", "channel": address}
        emulator = yaml.safe_load((CONFIGS / "emulator" / "odrive.yaml").read_text())
        emulator |= {"node_id": NODE_ID, "odrive": {"firmware": firmware}}
        emulator.pop("bus")
        with emulator_process(tmp_path, address, **emulator) as process:
            assert process.stdout is not None and '"started"' in process.stdout.readline()
            drive = ODriveDrive(bus, node_id=NODE_ID, input_limit=0.2, firmware=firmware)
            drive.configure()
            drive.activate()
            drive.command(0.0)  # then nothing: the drive's watchdog (0.1 s) latches
            wait_until(lambda: drive.read().drive_fault, 10.0, what="the watchdog error")
            drive.close()
            document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
            document["bus"] = bus
            document["drive"].update({"node_id": NODE_ID, "activate_timeout_s": 1.0})
            (tmp_path / "run.yaml").write_text(yaml.safe_dump(document))
            done = cli("clear-faults", str(tmp_path / "run.yaml"), timeout=60)
            assert done.returncode == 0 and done.stderr == "", done.stderr
            assert done.stdout.strip().splitlines() == [
                f"odrive-lab (odrive, node {NODE_ID}): faults {latched} -> 0x0"
            ]
            again = cli("clear-faults", str(tmp_path / "run.yaml"), timeout=60)
            assert again.returncode == 0, again.stderr
            assert again.stdout.strip().endswith("faults 0x0 -> 0x0")
