"""The fault matrix, feedback: frame loss, silence, duplicated/reordered/delayed frames, a frozen
counter, corrupted payloads and values outside the protocol's ranges. Each row runs the real CLI
against the in-process emulator with its fault knobs set (``sim/faults.py``), fixed seeds."""

from __future__ import annotations

import csv
import json
import math
import subprocess
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml

from drivers.errors import DecodeError
from drivers.pme1r import PME1RCodec, PME1RDrive
from sim.emulator import ControlCodec
from sim.faults import KNOBS
from tests.conftest import demo_config, long_run, run_cli
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel
from tests.faults.conftest import assert_motor_safe

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml
PERIOD = 0.01  # s, loop and sample period
TOLERANT_DRIVE_WATCHDOG = (
    0.5  # s, the emulated drive's command watchdog under demo_config(tolerant=True)
)


def _run(
    tmp_path: Path,
    duration: float,
    tolerant: bool = True,
    timeout: float = 60,
    long_run_lane: bool = False,
    **sections: Any,
) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    """``pieso-hil run`` of the demo config with ``sections``: the process, identified.yaml, run.json, run folder."""
    config = demo_config(
        tmp_path, unique_channel("flt"), tolerant, long_run_lane=long_run_lane, **sections
    )
    done = run_cli(
        "run",
        str(config),
        "--duration",
        str(duration),
        "--out",
        str(tmp_path / "runs"),
        timeout=timeout,
    )
    (run_dir,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    identified = yaml.safe_load((run_dir / "identified.yaml").read_text())
    return done, identified, json.loads((run_dir / "run.json").read_text()), run_dir


def _relative_error(identified: dict) -> float:
    return float(identified["convergence"]["relative_error_vs_emulator"])


def _trajectory(run_dir: Path) -> dict[str, np.ndarray]:
    """trajectory.csv (one row per tick) as columns."""
    with open(run_dir / "trajectory.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    return {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}


def _loss_fraction(samples: dict) -> float:
    return samples["lost"] / (samples["new"] + samples["lost"])


# --- the knobs and the driver's checks, in simulated time -----------------------------------------
def test_the_sim_control_knob_values_name_the_knobs_in_order() -> None:
    knob = ControlCodec().database.get_message_by_name("SimControl").get_signal_by_name("Knob")
    assert dict(knob.choices) == {i: name.upper() for i, name in enumerate(KNOBS)}
    assert knob.maximum == len(KNOBS) - 1


def _feedback(frames: list[can.Message], codec: PME1RCodec) -> list[can.Message]:
    return [f for f in frames if codec.name_of(f) == "PME1R_Feedback"]


def test_a_frozen_counter_repeats_the_last_frame_from_its_onset() -> None:
    channel, codec = unique_channel("flt"), PME1RCodec(1)
    with (
        sniffer(channel) as wire,
        emulator_on(
            channel, realtime=False, faults={"frozen_counter": True, "onset": 0.055}
        ) as emulator,
    ):
        emulator.advance_to(0.195)
        frames = _feedback(drain(wire), codec)
    counters = [codec.decode(f)[1]["Counter"] for f in frames]
    assert counters[:6] == [0, 1, 2, 3, 4, 5] and len(frames) == 20  # sample k at k * 10 ms
    assert (
        len({bytes(f.data) for f in frames[5:]}) == 1
    )  # from 0.06 s the frame of 0.05 s, counter included
    assert emulator.stats.samples == 6


def test_out_of_range_samples_do_not_decode_and_the_drive_rejects_them() -> None:
    channel, codec = unique_channel("flt"), PME1RCodec(1)
    with (
        sniffer(channel) as wire,
        emulator_on(channel, realtime=False, faults={"invalid_probability": 1.0}) as emulator,
    ):
        emulator.advance_to(0.195)
        frames = _feedback(drain(wire), codec)
    assert len(frames) == emulator.stats.fault_counts.invalid == 20
    for frame in frames:
        with pytest.raises(DecodeError):
            codec.decode(frame)
    drive = PME1RDrive({"interface": "virtual"})  # never configured: ingest only
    for i, frame in enumerate(frames):
        drive.ingest(frame, 0.01 * i)
    assert drive.take_samples() == [] and drive._counts["rejected"] == 20


def test_a_frame_that_decodes_but_cannot_be_the_next_sample_is_rejected() -> None:
    """A corrupted payload that fits the DBC: a counter far ahead of the time elapsed, or a position
    step no motion makes in 10 ms; rejected, and the next real sample is taken as usual."""
    codec, drive = PME1RCodec(1), PME1RDrive({"interface": "virtual"})

    def frame(counter: int, position: float) -> can.Message:
        return codec.encode(
            "PME1R_Feedback",
            {"Position": position, "Velocity": 0.0, "Counter": counter % 256, "Status": 1},
        )

    drive.ingest(frame(10, 1.0), 0.00)
    drive.ingest(frame(90, 1.0), 0.01)  # 80 samples ahead of 10 ms
    drive.ingest(frame(11, 5000.0), 0.01)  # 4999 rad in 10 ms
    drive.ingest(frame(11, 1.1), 0.01)
    drive.ingest(frame(14, 1.2), 0.04)  # two lost: a real gap
    assert [s.counter for s in drive.take_samples()] == [10, 11, 14]
    assert drive._counts["rejected"] == 2 and drive._counts["lost"] == 2


# --- 10 % random frame loss ----------------------------------------------------------------------
def _ten_percent_loss_run(
    folder: Path,
) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    return _run(
        folder,
        60,
        timeout=180,
        long_run_lane=True,
        emulator_yaml={"faults": {"loss_probability": 0.1, "seed": 11}},
    )


@long_run(_ten_percent_loss_run)
def test_10_percent_loss_goes_on_counts_lost_samples_and_identifies_within_5_percent_at_60_s(
    long_run_result: tuple[subprocess.CompletedProcess[str], dict, dict, Path],
) -> None:
    """Every frame is lost with probability 0.1: the run completes its 6000 ticks, the counter gaps
    are counted as lost samples (about 10 % of the samples), and b, d, q end within 5 %."""
    done, identified, run, _ = long_run_result
    assert done.returncode == 0, done.stderr
    assert run["reason"] == "completed" and run["fault"] is None
    assert run["loop"]["ticks"] == 6000
    samples = run["samples"]
    assert 0.08 <= _loss_fraction(samples) <= 0.12, samples
    assert (
        samples["lost"] <= run["emulator"]["fault_counts"]["dropped"]
    )  # every gap has a dropped frame behind it
    assert samples["rejected"] == 0 and samples["non_positive_dt"] == 0
    assert (
        samples["processed"] >= samples["new"] - samples["before_enabled"] - 3
    )  # every new sample observed but those before the drive enabled
    assert _relative_error(identified) <= 0.05, identified["parameters"]
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- 50 % loss and 200 ms bursts of silence ------------------------------------------------------
def test_half_loss_and_200_ms_silences_go_on_under_a_watchdog_wider_than_the_burst(
    tmp_path: Path,
) -> None:
    """The documented rule (README, Safety): the run stops only when no new sample came for
    ``feedback_timeout_ticks`` ticks in a row. With N = 40 (400 ms, wider than a 200 ms burst plus
    the losses around it) 50 % loss and six 200 ms silences do not
    stop it; commands go out every tick whatever the feedback, so the drive's command watchdog never
    trips and the longest gap it saw between commands stays within it."""
    faults = {
        "loss_probability": 0.5,
        "silence_start": 2.0,
        "silence_duration": 0.2,
        "silence_period": 1.0,
        "seed": 5,
    }
    done, _, run, _ = _run(
        tmp_path, 8, safety={"feedback_timeout_ticks": 40}, emulator_yaml={"faults": faults}
    )
    assert done.returncode == 0, done.stderr
    assert run["reason"] == "completed" and run["loop"]["ticks"] == 800
    emulator = run["emulator"]
    assert (
        emulator["fault_counts"]["silenced"] >= 6 * 20
    )  # six bursts of 20 samples (and their heartbeats)
    assert 0.45 <= _loss_fraction(run["samples"]) <= 0.65, run[
        "samples"
    ]  # 50 % iid, plus the silences
    assert (
        emulator["watchdog_trips"] == 0 and emulator["max_command_gap"] <= TOLERANT_DRIVE_WATCHDOG
    )
    assert_motor_safe(emulator, MAX_COMMAND)


@pytest.mark.parametrize("timeout_ticks", [3, 10])
def test_a_200_ms_silence_stops_a_narrower_watchdog_with_the_motor_zeroed(
    tmp_path: Path, timeout_ticks: int
) -> None:
    """By the same rule a 200 ms burst (at 2 s) stops a watchdog of 3 (the default) or 10 ticks
    (the demo's) before the burst ends: stale_feedback, the motor zeroed and disabled, exit 1.
    (With 3 ticks a frame that left late before the burst may stop it earlier: also by the rule.)"""
    faults = {"silence_start": 2.0, "silence_duration": 0.2}
    done, _, run, _ = _run(
        tmp_path,
        6,
        safety={"feedback_timeout_ticks": timeout_ticks},
        emulator_yaml={"faults": faults},
    )
    assert done.returncode == 1, done.stderr
    fault = run["fault"]
    assert run["reason"] == "fault" and fault["code"] == "stale_feedback", fault
    # the rule: exactly N ticks without a sample (more only if the tick that had the last sample ran
    # a period late, so N looks spanned less than N - 1 periods; such a tick is an overrun)
    assert fault["ticks_since_new_sample"] == timeout_ticks or run["loop"]["overruns"] > 0, fault
    assert (
        fault["t_s"] <= 2.2
    )  # loop time runs behind the emulator's: its t = 0 is after first feedback
    assert f"timeout {timeout_ticks} ticks" in fault["message"]
    if timeout_ticks == 10:  # 100 ms: the machine's jitter does not reach it, only the burst does
        emulator_t = run["emulator"]["enabled_at"] + fault["t_s"]  # the burst's clock
        assert run["emulator"]["fault_counts"]["silenced"] > 0 and emulator_t >= 2.0
    assert run["emulator"]["watchdog_trips"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


def test_half_loss_stops_the_default_3_tick_watchdog_by_the_rule(tmp_path: Path) -> None:
    """50 % iid loss against the default 3 ticks: 3 losses in a row come every ~16 samples, so the
    run stops within its first seconds with stale_feedback, never later than the rule's 3 ticks;
    the motor is zeroed; the fault names exactly 3 ticks (two losses in a row never trip it)."""
    done, _, run, _ = _run(
        tmp_path,
        10,
        safety={"feedback_timeout_ticks": 3},
        emulator_yaml={"faults": {"loss_probability": 0.5, "seed": 5}},
    )
    assert done.returncode == 1, done.stderr
    fault = run["fault"]
    assert fault["code"] == "stale_feedback", fault
    assert fault["ticks_since_new_sample"] == 3 or run["loop"]["overruns"] > 0, fault
    assert "timeout 3 ticks" in fault["message"]
    assert run["loop"]["ticks"] < 300
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- permanent silence (cable pulled) -------------------------------------------------------------
def test_silence_mid_run_zeroes_within_3_ticks_and_reports(tmp_path: Path) -> None:
    """The cable pulled at 3 s: within the default 3 ticks stale_feedback, zero command, drive
    disabled, fault on stderr and in run.json, both result files written, exit 1. (The emulated
    drive's own watchdog stays tolerant: the service's is under test.)"""
    done, identified, run, run_dir = _run(
        tmp_path,
        20,
        safety={"feedback_timeout_ticks": 3},
        emulator_yaml={"faults": {"silence_start": 3.0, "silence_duration": 1000.0}},
    )
    assert done.returncode == 1
    assert "stale_feedback" in done.stderr and "Traceback" not in done.stderr
    assert run["reason"] == "fault" and run["fault"]["code"] == "stale_feedback"
    assert run["fault"]["ticks_since_new_sample"] == 3 or run["loop"]["overruns"] > 0, run["fault"]
    assert run["loop"]["ticks"] < 1000
    assert (run_dir / "identified.yaml").is_file() and identified["parameters"]["b"]["value"] != 0.0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- duplicated, reordered and delayed frames -----------------------------------------------------
def _duplicated_reordered_delayed_run(
    folder: Path,
) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    faults = {"duplicate_probability": 0.1, "reorder_probability": 0.1, "delay": 0.02, "seed": 3}
    return _run(folder, 10, long_run_lane=True, emulator_yaml={"faults": faults})


@long_run(_duplicated_reordered_delayed_run)
def test_duplicated_reordered_and_delayed_frames_are_detected_by_the_counter(
    long_run_result: tuple[subprocess.CompletedProcess[str], dict, dict, Path],
) -> None:
    """10 % duplicated, 10 % reordered, every frame 20 ms late: the counter classifies them
    (duplicates and the late half of a swap are repeated samples, the early half leaves a gap that
    is counted lost); only samples whose counter advanced reach the observer, so no dt <= 0 (the
    observer raises on one) and the estimates' time only moves forward; identification as sane as
    without the faults. (A run of 10 s, asleep most of it: in the long-run lane.)"""
    done, identified, run, run_dir = long_run_result
    assert done.returncode == 0, done.stderr
    assert run["reason"] == "completed" and run["loop"]["ticks"] == 1000
    samples, counts = run["samples"], run["emulator"]["fault_counts"]
    assert counts["delayed"] > 1000 and counts["duplicated"] > 0 and counts["reordered"] > 0
    assert (
        samples["repeated"] >= 0.8 * (counts["duplicated"] + counts["reordered"]) * 100 / 120
    )  # feedback's share of the frames
    assert 0 < samples["lost"] <= counts["reordered"]  # no frame was dropped: every gap is a swap
    # every new sample is observed but the run's first, those before the drive was enabled, and
    # at most one a tick's drain left to the next tick when the run ended
    before = samples["before_enabled"] + 1
    assert samples["non_positive_dt"] == 0 and samples["processed"] >= samples["new"] - before - 2
    t = _trajectory(run_dir)["t"]
    assert np.all(np.diff(t) >= 0) and t[-1] > 9.5
    assert (
        _relative_error(identified) <= 0.25
    )  # 10 s of steps: 10 to 20 % with or without these faults


def _delayed_feedback_run(
    folder: Path,
) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    return _run(
        folder,
        20,
        long_run_lane=True,
        emulator_yaml={"faults": {"delay": 0.02}},
        observer={"input_delay_ticks": 2},
    )


@long_run(_delayed_feedback_run)
def test_a_known_feedback_delay_configured_as_input_delay_ticks_is_compensated(
    long_run_result: tuple[subprocess.CompletedProcess[str], dict, dict, Path],
) -> None:
    """Every frame 20 ms late (two ticks): the counter cannot see it, and paired with the newest
    command the estimates are biased (10.4 % at 20 s, measured; 3.6 % without the delay). With
    ``observer.input_delay_ticks: 2`` each sample gets the command sent two ticks earlier, the one
    the drive held: within 6 % at 20 s (4.1 % measured)."""
    done, identified, run, _ = long_run_result
    assert done.returncode == 0, done.stderr
    assert (
        run["observer"]["input_delay_ticks"] == 2
        and identified["input"]["delay_ticks"] == 2
        and run["emulator"]["fault_counts"]["delayed"] > 1900
    )
    assert _relative_error(identified) <= 0.06, identified["parameters"]
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- frozen values: a stale counter ---------------------------------------------------------------
def test_a_frozen_counter_is_lost_feedback(tmp_path: Path) -> None:
    """From 3 s the drive repeats its last feedback frame, counter included: every repeat is counted
    as a repeated sample, none is new, and the feedback watchdog stops the run (stale_feedback after
    its 20 ticks); the motor is zeroed."""
    faults = {"frozen_counter": True, "onset": 3.0}
    done, _, run, _ = _run(tmp_path, 10, emulator_yaml={"faults": faults})
    assert done.returncode == 1, done.stderr
    fault = run["fault"]
    # t_s is loop time; the onset is the emulator's, whose clock is ahead by when the drive enabled
    emulator_t = run["emulator"]["enabled_at"] + fault["t_s"]
    assert fault["code"] == "stale_feedback" and emulator_t >= 3.0 and fault["t_s"] <= 3.5, fault
    assert (
        run["samples"]["repeated"] >= 15
    )  # one repeat per 10 ms for the watchdog's 20 ticks, less jitter
    assert run["samples"]["rejected"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- corrupted payloads, non-finite and out-of-range values ---------------------------------------
def _corrupted_and_out_of_range_run(
    folder: Path,
) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    faults = {"corrupt_probability": 0.05, "invalid_probability": 0.05, "seed": 2}
    return _run(folder, 10, long_run_lane=True, emulator_yaml={"faults": faults})


@long_run(_corrupted_and_out_of_range_run)
def test_corrupted_and_out_of_range_frames_are_rejected_and_counted(
    long_run_result: tuple[subprocess.CompletedProcess[str], dict, dict, Path],
) -> None:
    """5 % of frames with random payloads (0 to 8 random bytes) and 5 % of samples with values
    outside the DBC (velocity raw -32768, status bits 6-7): each is rejected and counted, the samples
    they carried show as counter gaps, the run goes on and nothing but finite estimates and
    commands come out of it. (A run of 10 s, asleep most of it: in the long-run lane.)"""
    done, identified, run, run_dir = long_run_result
    assert done.returncode == 0, done.stderr
    assert run["reason"] == "completed" and run["loop"]["ticks"] == 1000
    samples, counts = run["samples"], run["emulator"]["fault_counts"]
    assert counts["invalid"] > 20 and counts["corrupted"] > 20
    # every out-of-range sample (but those sent before the drive opened its bus) and the corrupted
    # feedback and heartbeats (SimStatus frames are not the drive's)
    assert 0.9 * counts["invalid"] <= samples["rejected"] <= counts["invalid"] + counts["corrupted"]
    assert samples["lost"] <= samples["rejected"]  # no frame dropped: every gap is a rejected frame
    trajectory = _trajectory(run_dir)
    assert all(np.all(np.isfinite(column)) for column in trajectory.values())
    assert all(
        math.isfinite(identified["parameters"][name]["value"])
        for name in identified["parameter_names"]
    )
    assert _relative_error(identified) <= 0.25
    assert_motor_safe(run["emulator"], MAX_COMMAND)


def test_non_finite_estimates_from_an_odrive_are_rejected_and_counted(tmp_path: Path) -> None:
    """The ODrive personality's float32 estimates can carry NaN, infinities and 2e5 rev/s: 10 % of
    samples do. Each is rejected and counted; nothing non-finite reaches the observer (trajectory.csv
    all finite) or the motor."""
    config = demo_config(
        tmp_path,
        unique_channel("flt-odrive"),
        protocol="odrive",
        emulator_yaml={"faults": {"invalid_probability": 0.1, "seed": 4}},
    )
    done = run_cli(
        "run", str(config), "--duration", "6", "--out", str(tmp_path / "runs"), timeout=60
    )
    assert done.returncode == 0, done.stderr
    (run_dir,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["reason"] == "completed" and run["loop"]["ticks"] == 600
    invalid = run["emulator"]["fault_counts"]["invalid"]
    assert (
        invalid > 30 and 0.9 * invalid <= run["samples"]["rejected"] <= invalid
    )  # those before configure are missed
    assert all(np.all(np.isfinite(column)) for column in _trajectory(run_dir).values())
    assert_motor_safe(run["emulator"], yaml.safe_load(config.read_text())["safety"]["max_command"])
