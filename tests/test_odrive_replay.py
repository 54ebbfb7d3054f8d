"""Replays of ODrive logs from any host: ODrive's DBC or its 4-byte example frames, another frame mix and
RTR requests give the same parameters; an unusable log is one line and a non-zero exit; the run's
samples end where the drive leaves closed loop, a re-entry being a second segment; .mf4 without
its reader is one line."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import can
import pytest
import yaml

from drivers.odrive_cansimple import ODriveCodec
from pieso_hil.config import RunConfig
from pieso_hil.offline.replay import ReplayError, replay_log
from tests.odrive_reference import reference_decode, reference_encode
from tests.odrive_sim import (
    NODE_ID,
    SimulatedRun,
    simulated_run,
    write_candump_log,
    write_log,
)

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
CODEC = ODriveCodec(NODE_ID)


def _config_document(tmp_path: Path) -> Path:
    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    document["drive"]["node_id"] = NODE_ID
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(document))
    return path


def _config(tmp_path: Path, **drive: object) -> RunConfig:
    document = yaml.safe_load(_config_document(tmp_path).read_text())
    document["drive"].update(drive)
    return RunConfig.model_validate(document)


@pytest.fixture(scope="module")
def run() -> SimulatedRun:
    return simulated_run(15.0, amplitude=0.02)


def _as_odrive_dbc_host(frames: list[can.Message]) -> list[can.Message]:
    """The host's frames as a host with ODrive's DBC sends them (cantools encode of ODrive's file),
    plus what such hosts also put on the bus: RTR requests and another node's commands."""
    out: list[can.Message] = []
    for frame in frames:
        if frame.is_rx or frame.is_extended_id:
            out.append(frame)
            continue
        name, signals = reference_decode("0.6", frame)
        again = reference_encode("0.6", NODE_ID, name, signals)
        again.timestamp, again.channel, again.is_rx = frame.timestamp, frame.channel, False
        out.append(again)
        if (
            name == "Set_Input_Torque"
        ):  # a ros_odrive-like mix: requests and node 4's velocity setpoint
            for request in ("Get_Encoder_Estimates", "Get_Iq"):
                cmd = 0x09 if request == "Get_Encoder_Estimates" else 0x14
                out.append(
                    can.Message(
                        timestamp=frame.timestamp,
                        arbitration_id=NODE_ID << 5 | cmd,
                        is_extended_id=False,
                        is_remote_frame=True,
                        dlc=8,
                        channel=frame.channel,
                    )
                )
            vel = reference_encode(
                "0.6", 4, "Set_Input_Vel", {"Input_Vel": 1.0, "Input_Torque_FF": 0.0}
            )
            vel.timestamp, vel.channel = frame.timestamp, frame.channel
            out.append(vel)
    return out


def _as_4_byte_host(frames: list[can.Message]) -> list[can.Message]:
    """Set_Axis_State and Set_Input_Torque as ODrive's own example packs them: 4 bytes."""
    out = []
    for frame in frames:
        if not frame.is_rx and CODEC.name_of(frame) in ("Set_Axis_State", "Set_Input_Torque"):
            frame = can.Message(
                timestamp=frame.timestamp,
                arbitration_id=frame.arbitration_id,
                is_extended_id=False,
                data=bytes(frame.data[:4]),
                dlc=4,
                channel=frame.channel,
            )
        out.append(frame)
    return out


def test_logs_of_other_odrive_hosts_give_the_same_parameters(
    run: SimulatedRun, tmp_path: Path
) -> None:
    config = _config(tmp_path)
    original = replay_log(write_log(run.frames, tmp_path / "ours.log"), config)
    theta = original.pipeline.identification.observer.theta_hat
    b = run.true_parameters[0]
    assert abs(theta[0] - b) / b < 0.10 and original.counts.damaged == 0
    other = _as_odrive_dbc_host(run.frames)
    for path in (
        write_log(other, tmp_path / "odrive_dbc.log"),
        write_log(_as_4_byte_host(run.frames), tmp_path / "four_byte.log"),
        # what candump -l beside such a host records: no direction, absolute stamps, RTR as R8
        write_candump_log(other, tmp_path / "candump.log"),
    ):
        result = replay_log(path, config)
        assert result.counts.damaged == 0, result.counts.errors
        assert result.counts.command_frames == original.counts.command_frames
        assert list(result.pipeline.identification.observer.theta_hat) == pytest.approx(
            list(theta), abs=1e-9
        )
    rtr = sum(1 for f in other if f.is_remote_frame)
    for name in ("odrive_dbc", "candump"):
        result = replay_log(tmp_path / f"{name}.log", config)
        assert result.counts.requests == rtr > 0
    assert "#R8\n" in (tmp_path / "candump.log").read_text()


def test_a_0_5_log_with_its_0_byte_clear_errors_replays(tmp_path: Path) -> None:
    """A 0.5 host's log (0.5's heartbeat, a Clear_Errors with no data before the enable) replays
    with drive.firmware 0.5, and with auto (0.6's layout: the same Axis_Error and Axis_State bytes)
    to the same parameters."""
    run = simulated_run(15.0, firmware="0.5", amplitude=0.02)
    clear = can.Message(
        timestamp=0.04, arbitration_id=NODE_ID << 5 | 0x18, is_extended_id=False, data=b""
    )
    clear.channel, clear.is_rx = "can0", False
    frames = sorted([clear, *run.frames], key=lambda f: f.timestamp)
    path = write_candump_log(frames, tmp_path / "fw05.log")
    assert f"{NODE_ID << 5 | 0x18:03X}#\n" in path.read_text()
    thetas = []
    for firmware in ("0.5", "auto"):
        result = replay_log(path, _config(tmp_path, firmware=firmware))
        assert result.counts.damaged == 0, result.counts.errors
        assert len(result.segments) == 1
        thetas.append(list(result.pipeline.identification.observer.theta_hat))
    b = run.true_parameters[0]
    assert abs(thetas[0][0] - b) / b < 0.10
    assert thetas[1] == pytest.approx(thetas[0], abs=1e-9)


def test_the_runs_samples_end_when_the_drive_reports_an_error(
    run: SimulatedRun, tmp_path: Path
) -> None:
    """Heartbeats that report an Axis_Error while the axis is still in closed loop end the samples
    there: the log gives the estimates of the same log cut at the first of them."""
    config = _config(tmp_path)
    heartbeats = [f for f in run.frames if CODEC.name_of(f) == "Heartbeat"]
    faulted_from = heartbeats[len(heartbeats) // 2].timestamp
    frames = []
    for frame in run.frames:
        if CODEC.name_of(frame) == "Heartbeat" and frame.timestamp >= faulted_from:
            _, signals = CODEC.decode(frame)
            # in closed loop until the run's end (its IDLE tail stays): only the error tells
            data = CODEC.encode("Heartbeat", {**signals, "Axis_Error": 0x20}).data  # DRV_FAULT
            frame = can.Message(
                timestamp=frame.timestamp,
                arbitration_id=frame.arbitration_id,
                is_extended_id=False,
                data=data,
                channel=frame.channel,
            )
        frames.append(frame)
    assert CODEC.decode(heartbeats[len(heartbeats) // 2])[1]["Axis_State"] == 8
    cut = [f for f in frames if f.timestamp <= faulted_from]
    faulted = replay_log(write_log(frames, tmp_path / "faulted.log"), config)
    short = replay_log(write_log(cut, tmp_path / "cut.log"), config)
    assert list(faulted.pipeline.identification.observer.theta_hat) == list(
        short.pipeline.identification.observer.theta_hat
    )
    assert len(faulted.segments) == 1 and faulted.segments[0].end_s <= faulted_from + 1e-6
    assert faulted.counts.feedback_samples > short.counts.feedback_samples + 300


def test_a_log_without_commands_or_feedback_is_one_line_and_a_non_zero_exit(
    run: SimulatedRun, tmp_path: Path, cli
) -> None:
    config = _config_document(tmp_path)
    no_commands = [f for f in run.frames if f.is_rx]
    no_feedback = [f for f in run.frames if CODEC.name_of(f) != "Get_Encoder_Estimates"]
    for name, frames, reason in (
        ("no_commands", no_commands, "no command frame of drive odrive-lab (odrive, node 3)"),
        ("no_feedback", no_feedback, "no feedback sample of drive odrive-lab (odrive, node 3)"),
    ):
        path = write_log(frames, tmp_path / f"{name}.log")
        done = cli(
            "replay",
            str(path),
            "--config",
            str(config),
            "--out",
            str(tmp_path / "out"),
            timeout=120,
        )
        assert done.returncode == 1 and "Traceback" not in done.stderr
        assert done.stderr.strip().splitlines() == [
            f"pieso-hil: replay stopped: {path}: {reason}"
            + (": the samples cannot be paired with an input" if name == "no_commands" else "")
        ]


def test_the_runs_samples_end_when_the_drive_leaves_closed_loop_and_a_reentry_is_a_segment(
    tmp_path: Path, cli
) -> None:
    """A sniffer's log that outlasts the run (the drive IDLE, still sending estimates) gives the
    run's estimates exactly; a second enable later is reported as segment 2."""
    config = _config(tmp_path)
    first = simulated_run(10.0, amplitude=0.02, tail_s=2.0)
    idle_at = max(
        f.timestamp for f in first.frames if not f.is_rx and CODEC.name_of(f) == "Set_Axis_State"
    )
    idle_reported = min(
        f.timestamp
        for f in first.frames
        if CODEC.name_of(f) == "Heartbeat"
        and f.timestamp > idle_at
        and CODEC.decode(f)[1]["Axis_State"] == 1
    )
    cut = [
        f for f in first.frames if f.timestamp <= idle_reported
    ]  # the log stopped when the drive said IDLE
    long = replay_log(write_log(first.frames, tmp_path / "long.log"), config)
    short = replay_log(write_log(cut, tmp_path / "short.log"), config)
    assert list(long.pipeline.identification.observer.theta_hat) == list(
        short.pipeline.identification.observer.theta_hat
    )
    assert (
        len(long.segments) == 1
        and long.segments[0].end_s <= idle_reported + 1e-6 <= idle_at + 0.1 + 1e-6
    )
    assert (
        long.counts.feedback_samples >= short.counts.feedback_samples + 150
    )  # the 2 s tail: not observed
    twice = simulated_run(10.0, amplitude=0.02, tail_s=1.0, reentry_s=5.0)
    result = replay_log(write_log(twice.frames, tmp_path / "twice.log"), config)
    assert [s.processed > 400 for s in result.segments] == [True, True]
    assert result.segments[0].end_s < result.segments[1].start_s
    assert result.counts.processed == result.segments[0].processed
    done = cli(
        "replay",
        str(tmp_path / "twice.log"),
        "--config",
        str(_config_document(tmp_path)),
        "--out",
        str(tmp_path / "out"),
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "segment 2 (re-entry, " in done.stdout


#: the CLI with asammdf hidden (an import of it fails), whether or not it is installed here
_CLI_WITHOUT_ASAMMDF = (
    "import sys; sys.modules['asammdf'] = None; "
    "from pieso_hil.cli import main; sys.exit(main(sys.argv[1:]))"
)


def test_mf4_without_its_reader_is_one_line_naming_the_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Runs whether asammdf is installed or not: it is hidden from python-can's MF4 reader."""
    import can.io.mf4

    monkeypatch.setattr(can.io.mf4, "asammdf", None)  # what python-can sets when it is missing
    path = tmp_path / "capture.mf4"
    path.write_bytes(b"MDF     4.10    " + bytes(48))
    with pytest.raises(ReplayError, match=r"reading \.mf4 needs the asammdf package"):
        replay_log(path, _config(tmp_path))
    args = ["replay", str(path), "--config", str(_config_document(tmp_path))]
    done = subprocess.run(
        [sys.executable, "-c", _CLI_WITHOUT_ASAMMDF, *args, "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert done.returncode == 1 and done.stderr.strip().splitlines() == [
        f"pieso-hil: replay stopped: {path}: reading .mf4 needs the asammdf package (pip install asammdf)"
    ]


def test_rtr_frames_are_requests_not_damage(run: SimulatedRun, tmp_path: Path) -> None:
    requests = [
        can.Message(
            timestamp=f.timestamp,
            arbitration_id=NODE_ID << 5 | 0x0E,
            is_extended_id=False,
            is_remote_frame=True,
            dlc=8,
            channel=f.channel,
        )
        for f in run.frames[::50]
    ]
    frames = sorted(run.frames + requests, key=lambda f: f.timestamp)
    result = replay_log(write_log(frames, tmp_path / "rtr.log"), _config(tmp_path))
    assert result.counts.requests == len(requests) and result.counts.damaged == 0


def _shifted(frames: list[can.Message], after: int, by_s: float) -> list[can.Message]:
    """The frames with every stamp from frame ``after`` on moved by ``by_s``."""
    out = [copy.copy(frame) for frame in frames]
    for frame in out[after:]:
        frame.timestamp += by_s
    return out


@pytest.mark.parametrize("step_s", [-5.0, 5.0, 3600.0])
def test_a_host_clock_step_in_an_odrive_log_is_taken_out(
    run: SimulatedRun, tmp_path: Path, step_s: float
) -> None:
    """ODrive's samples carry no counter: a step back is the host's clock (a log's frames are in
    the order they came), a jump forward one if the position across it moved as one interval at the
    velocity does. Either is taken out: the same samples and parameters as the log without it
    (before: a step back dropped 5 s of samples as repeated and b came out of the wrong sign; a
    jump forward was bridged as a gap, an hour's giving b of the wrong sign too; all silently)."""
    config = _config(tmp_path)
    reference = replay_log(write_log(run.frames, tmp_path / "ours.log"), config)
    half = len(run.frames) // 2
    result = replay_log(
        write_log(_shifted(run.frames, half, step_s), tmp_path / "step.log"), config
    )
    assert result.counts.processed == reference.counts.processed
    assert result.counts.lost_samples == reference.counts.lost_samples == 0
    assert list(result.pipeline.identification.observer.theta_hat) == pytest.approx(
        list(reference.pipeline.identification.observer.theta_hat), rel=1e-9
    )
    (note,) = result.counts.clock_steps
    direction = "step back" if step_s < 0 else "jump"
    assert f"bus timestamps {direction} by {abs(step_s):.1f} s" in note
    assert "a host clock step, taken out" in note and len(result.segments) == 1


def test_received_frames_recorded_after_a_later_sent_one_are_no_clock_step(
    run: SimulatedRun, tmp_path: Path
) -> None:
    """A loop of several drives writes one drive's command before it reads that drive's frames of
    the tick (it served the other drives between), so its log has received frames after a sent
    one stamped up to a tick later: here every command stamped 30 ms late. The received frames'
    stamps are the clock; no step is taken out, and the samples and parameters are the log's
    without the shift (before: a step back taken out at every such frame, dates moved, b 6 % off
    in a several-drive run's ODrive folder)."""
    config = _config(tmp_path)
    reference = replay_log(write_log(run.frames, tmp_path / "ours.log"), config)
    late = [copy.copy(frame) for frame in run.frames]
    for frame in late:
        if not frame.is_rx:
            frame.timestamp += 0.03
    result = replay_log(write_log(late, tmp_path / "late.log"), config)
    assert result.counts.clock_steps == [] and len(result.segments) == 1
    assert result.counts.processed == reference.counts.processed
    assert result.counts.lost_samples == reference.counts.lost_samples == 0
    assert list(result.pipeline.identification.observer.theta_hat) == pytest.approx(
        list(reference.pipeline.identification.observer.theta_hat), rel=1e-9
    )


def test_a_hole_in_an_odrive_log_ends_the_run_s_samples_and_what_follows_is_a_segment(
    run: SimulatedRun, tmp_path: Path
) -> None:
    """3 s of frames missing while the axis moves: the position across the jump is not one
    interval's, so it is a hole, which nothing bridges: the run's samples end before it and the
    rest is a second segment at the log's own times; the lost samples are the ones due meanwhile."""
    config = _config(tmp_path)
    frames = run.frames
    cut = frames[len(frames) // 2].timestamp
    kept = [frame for frame in frames if not cut <= frame.timestamp < cut + 3.0]
    path = write_log(kept, tmp_path / "hole.log")
    result = replay_log(path, config)
    (note,) = result.counts.clock_steps
    assert "jump by 3.0 s" in note and "a hole in the log" in note
    first, second = result.segments
    start = frames[0].timestamp
    assert first.end_s < cut - start and second.begins == "after a hole"
    assert cut - start + 3.0 <= second.start_s < cut - start + 3.05
    assert result.counts.processed == first.processed and 295 <= result.counts.lost_samples <= 305
    done = subprocess.run(
        [sys.executable, "-m", "pieso_hil", "replay", str(path), "--out", str(tmp_path / "out")]
        + ["--config", str(_config_document(tmp_path))],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "segment 2 (after a hole, " in done.stdout
    assert "samples lost (due at the drive's period against those received" in done.stdout
