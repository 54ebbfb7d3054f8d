"""Recording and replay: a run's own can.log reproduces it; CSV samples identify; damage is handled."""

from __future__ import annotations

import copy
import csv
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.pme1r import RESTART_SAMPLES, PME1RCodec
from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.excitation import Excitation, ExcitationSettings
from pieso_hil.offline.replay import ReplayError, replay_csv, replay_log
from sim.config import load_emulator_config
from sim.pme1r import PME1RPhysics

from .conftest import CONFIGS, demo_config, lane_fixture, run_cli
from .emulator_helpers import unique_channel

DEMO = CONFIGS / "pme1r_demo.yaml"


def _live_run(root: Path) -> Path:
    """A live 10 s run of the demo against the in-process emulator; returns its run folder."""
    config = demo_config(root, unique_channel("replay"), long_run_lane=True)
    done = run_cli("run", str(config), "--duration", "10", "--out", str(root / "runs"), timeout=120)
    assert done.returncode == 0, done.stderr
    (run_dir,) = (root / "runs").iterdir()
    return run_dir


live_run = lane_fixture("live_run", _live_run)  # asleep most of its 10 s: in the long-run lane


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def test_replay_of_a_runs_own_log_reproduces_it_sample_for_sample(
    live_run: Path, tmp_path: Path
) -> None:
    assert {"can.log", "config.yaml", "trajectory.csv", "identified.yaml", "run.json"} <= {
        p.name for p in live_run.iterdir()
    }
    done = run_cli("replay", str(live_run / "can.log"), "--out", str(tmp_path), timeout=120)
    assert done.returncode == 0, done.stderr
    (replay_dir,) = tmp_path.iterdir()
    live, replayed = _rows(live_run / "trajectory.csv"), _rows(replay_dir / "trajectory.csv")
    run = json.loads((live_run / "run.json").read_text())
    # one row per tick the loop ran (a loaded machine skips deadlines: counted, not recorded)
    assert len(live) == run["loop"]["ticks_run"] == run["sinks"]["trajectory"]["handled"]
    assert run["loop"]["ticks_run"] + run["loop"]["missed_deadlines"] == 1000
    assert len(live) > 500
    by_time = {row["t"]: row for row in replayed}
    names = ("theta_b", "theta_d", "theta_q")
    worst = 0.0
    for row in live:
        twin = by_time[
            row["t"]
        ]  # every sample the live loop reported is in the replay, at the same time
        worst = max(worst, max(abs(float(row[n]) - float(twin[n])) for n in names))
    assert worst <= 1e-9
    live_identified = yaml.safe_load((live_run / "identified.yaml").read_text())
    replay_identified = yaml.safe_load((replay_dir / "identified.yaml").read_text())
    for name in ("b", "d", "q"):
        assert replay_identified["parameters"][name]["value"] == pytest.approx(
            live_identified["parameters"][name]["value"], abs=1e-9
        )


def test_other_formats_and_a_plain_candump_replay_the_same(live_run: Path, tmp_path: Path) -> None:
    config = load_config(live_run / "config.yaml", RunConfig)
    reference = replay_log(live_run / "can.log", config)
    blf = tmp_path / "run.blf"
    with can.Logger(str(blf)) as writer:
        for message in can.LogReader(str(live_run / "can.log")):
            writer.on_message_received(message)
    # can-utils' `candump -l` writes no R/T direction: the driver tells commands from feedback by id
    plain = tmp_path / "candump.log"
    plain.write_text(
        "".join(
            line.rsplit(" ", 1)[0] + "\n"
            for line in (live_run / "can.log").read_text().splitlines()
        )
    )
    for path in (blf, plain):
        result = replay_log(path, config)
        assert result.counts.processed == reference.counts.processed
        assert np.allclose(
            result.theta_hat[-1], reference.theta_hat[-1], rtol=0, atol=1e-6
        )  # BLF stores ns-rounded stamps


def _emulator_csv(path: Path, seconds: float, seed: int = 3) -> tuple[float, float, float]:
    """Samples of the emulator's physics under the demo's excitation, as a lab DAQ would log them."""
    physics = PME1RPhysics(
        load_emulator_config(CONFIGS / "emulator" / "pme1r.yaml").plant, seed=seed
    )
    excitation = Excitation(
        ExcitationSettings(amplitude=0.5, seed=seed, position_window=(-50.0, 50.0))
    )
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["t", "u", "position", "velocity"])
        for j in range(int(seconds * 100) + 1):
            position, velocity = physics.measure()
            u = excitation.next(j * 0.01, position, velocity)
            writer.writerow([f"{j * 0.01:.2f}", repr(u), repr(position), repr(velocity)])
            physics.advance(u, 0.01)
    return physics.rigid_parameters()


def test_csv_from_the_emulators_physics_identifies_within_3_percent(tmp_path: Path) -> None:
    true = np.array(_emulator_csv(tmp_path / "daq.csv", 120.0))
    done = run_cli(
        "replay",
        str(tmp_path / "daq.csv"),
        "--config",
        str(DEMO),
        "--out",
        str(tmp_path / "out"),
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    (run_dir,) = (tmp_path / "out").iterdir()
    identified = yaml.safe_load((run_dir / "identified.yaml").read_text())
    values = np.array([identified["parameters"][n]["value"] for n in ("b", "d", "q")])
    assert np.linalg.norm(values - true) / np.linalg.norm(true) <= 0.03


# -- damaged input ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_log(live_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("small") / "can.log"
    path.write_text("".join((live_run / "can.log").read_text().splitlines(keepends=True)[:400]))
    shutil.copy(live_run / "config.yaml", path.parent / "config.yaml")
    return path


def _truncate_last_feedback(lines: list[str]) -> list[str]:
    """A file cut in the middle of its last line, which is a feedback frame."""
    last = max(i for i, line in enumerate(lines) if " 181#" in line)
    return lines[:last] + [lines[last][: lines[last].index("#") + 7]]


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (_truncate_last_feedback, "does not decode"),
        (lambda lines: lines[:100] + ["this is not a frame\n"] + lines[100:], "unparsable line"),
        (
            lambda lines: lines[:100] + ["(1797063485.952483) vcan0 181#00\n"] + lines[100:],
            "does not decode",
        ),
    ],
)
def test_damaged_logs_are_skipped_and_counted_or_stop_with_file_line_and_reason(
    small_log: Path, tmp_path: Path, damage, reason: str
) -> None:
    lines = small_log.read_text().splitlines(keepends=True)
    damaged = tmp_path / "can.log"
    damaged.write_text("".join(damage(lines)))
    shutil.copy(small_log.parent / "config.yaml", tmp_path / "config.yaml")
    skipped = run_cli("replay", str(damaged), "--out", str(tmp_path / "out"), timeout=60)
    assert skipped.returncode == 0, skipped.stderr
    assert "skipped 1 damaged" in skipped.stdout and reason in skipped.stdout
    stopped = run_cli(
        "replay", str(damaged), "--on-error", "stop", "--out", str(tmp_path / "out"), timeout=60
    )
    assert stopped.returncode == 1 and "Traceback" not in stopped.stderr
    assert (
        f"{damaged}:" in stopped.stderr
        and reason in stopped.stderr
        and len(stopped.stderr.strip().splitlines()) == 1
    )


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.integers(0, 399),
            st.sampled_from(["drop", "garble", "truncate", "insert"]),
            st.text(max_size=30),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_mutated_logs_never_raise_anything_but_the_documented_error(
    small_log: Path, mutations: list
) -> None:
    lines = small_log.read_text().splitlines(keepends=True)
    for index, kind, text in mutations:
        index %= len(lines)
        if kind == "drop":
            del lines[index]
        elif kind == "garble":
            lines[index] = text.replace("\n", " ") + "\n"
        elif kind == "truncate":
            lines[index] = lines[index][: len(text)] + "\n"
        else:
            lines.insert(index, text.replace("\n", " ") + "\n")
    path = small_log.parent / "mutated.log"
    path.write_text("".join(lines), encoding="utf-8", errors="replace")
    config = load_config(small_log.parent / "config.yaml", RunConfig)
    result = replay_log(path, config, on_error="skip")
    assert result.counts.processed <= 200
    try:
        replay_log(path, config, on_error="stop")
    except ReplayError as error:
        assert str(error).startswith(str(path) + ":")


def test_damaged_csv_rows(tmp_path: Path) -> None:
    _emulator_csv(tmp_path / "daq.csv", 2.0)
    lines = (tmp_path / "daq.csv").read_text().splitlines(keepends=True)
    lines[10] = "0.09,abc,0.1,0.2\n"  # unparsable
    lines[20] = "0.19,nan,0.1,0.2\n"  # non-finite
    lines[30] = "0.01,0.1,0.1,0.2\n"  # t goes back
    lines[40] = "0.39,0.1\n"  # a column short
    (tmp_path / "bad.csv").write_text("".join(lines))
    config = load_config(DEMO, RunConfig)
    result = replay_csv(tmp_path / "bad.csv", config, on_error="skip")
    assert result.counts.damaged == 4 and result.counts.processed == len(lines) - 1 - 4
    with pytest.raises(ReplayError, match=r"bad.csv:11: unparsable row"):
        replay_csv(tmp_path / "bad.csv", config, on_error="stop")
    (tmp_path / "noheader.csv").write_text("1,2,3\n")
    with pytest.raises(
        ReplayError, match=r"noheader.csv:1: header must name the columns t, u, position"
    ):
        replay_csv(tmp_path / "noheader.csv", config)


# -- the log's timing: host clock steps and holes ---------------------------------------------


def _stamp(line: str) -> float:
    return float(line[1 : line.index(")")])


def _restamped(line: str, stamp: float) -> str:
    return f"({stamp:.6f})" + line[line.index(")") + 1 :]


@pytest.mark.parametrize("step_s", [5.0, -5.0, 3600.0])
def test_a_host_clock_step_in_the_stamps_is_taken_out_and_the_replay_goes_on(
    live_run: Path, tmp_path: Path, step_s: float
) -> None:
    """The host's clock steps by ``step_s`` halfway (every later stamp moves; the drive's counter
    runs on): the drive's samples are timed by its counter, so the replay goes on across it and
    names the step (before: every later frame rejected as "does not decode", exit 0 on half). An
    hour forward is 1406 wraps of the 8-bit counter and 64 samples: a hole of that many fits the
    counter as well, and was taken for one (359,936 samples lost, b 53 for 24)."""
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    half = len(lines) // 2
    stepped = tmp_path / "can.log"
    stepped.write_text(
        "".join(lines[:half] + [_restamped(line, _stamp(line) + step_s) for line in lines[half:]])
    )
    shutil.copy(live_run / "config.yaml", tmp_path / "config.yaml")
    done = run_cli("replay", str(stepped), "--out", str(tmp_path / "out"), timeout=120)
    assert done.returncode == 0, done.stderr
    # named at the drive's first frame after it (the emulator's status frames, another node's,
    # are no clock of the drive's)
    codec = PME1RCodec(1)
    after = 1 + next(i for i in range(half, len(lines)) if codec.owns(_frame_of(lines[i])))
    assert (
        f"{stepped}:{after}: bus timestamps jump by {step_s:.1f} s and the drive's sample"
        " counter runs on: a host clock step, taken out"
    ) in done.stdout
    assert "damaged" not in done.stdout and "lost" not in done.stdout
    config = load_config(live_run / "config.yaml", RunConfig)
    reference, result = replay_log(live_run / "can.log", config), replay_log(stepped, config)
    assert result.counts.processed == reference.counts.processed
    assert np.array_equal(result.t, reference.t)
    # the one command sent across the step has its latency from stamps of either side
    assert np.allclose(result.theta_hat[-1], reference.theta_hat[-1], rtol=1e-2, atol=1e-2)


def test_a_hole_in_the_log_is_one_line_with_the_lost_samples_and_the_largest_gap(
    live_run: Path, tmp_path: Path
) -> None:
    """Frames of 2 s deleted: the summary says how many samples the drive's counter lost and
    where the largest gap ends (before: only run.json's ``lost_samples``)."""
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    cut = _stamp(lines[len(lines) // 2])
    kept = [line for line in lines if not cut <= _stamp(line) < cut + 2.0]
    holed = tmp_path / "can.log"
    holed.write_text("".join(kept))
    shutil.copy(live_run / "config.yaml", tmp_path / "config.yaml")
    after = next(
        number
        for number, line in enumerate(kept, start=1)
        if _stamp(line) >= cut + 2.0 and " 181#" in line
    )
    done = run_cli("replay", str(holed), "--out", str(tmp_path / "out"), timeout=120)
    assert done.returncode == 0, done.stderr
    (run_dir,) = (tmp_path / "out").iterdir()
    samples = json.loads((run_dir / "run.json").read_text())["samples"]
    assert 195 <= samples["lost_samples"] <= 205
    (line,) = [line for line in done.stdout.splitlines() if "samples lost" in line]
    gap = samples["largest_gap_s"]
    assert 1.95 <= gap <= 2.05 and samples["largest_gap_at"] == f"{holed}:{after}"
    assert line == (
        f"  {samples['lost_samples']} samples lost (the drive's counter); the largest gap"
        f" {gap:.2f} s, before {holed}:{after}"
    )


def test_a_hole_that_a_heartbeat_ends_is_still_judged_by_the_next_sample(
    live_run: Path, tmp_path: Path
) -> None:
    """2 s cut so that the first frame after the hole is a heartbeat, which carries no counter:
    the feedback after it still finds the hole (lost samples, no damage), not a clock step taken
    out undecided at the heartbeat, against which every later sample's counter would be wrong."""
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    half = len(lines) // 2
    cut = _stamp(lines[half])
    heartbeat = next(
        index
        for index, line in enumerate(lines)
        if _stamp(line) >= cut + 2.0 and line.split()[2].startswith("701#")
    )
    holed = tmp_path / "can.log"
    holed.write_text("".join(lines[:half] + lines[heartbeat:]))
    config = load_config(live_run / "config.yaml", RunConfig)
    reference, result = replay_log(live_run / "can.log", config), replay_log(holed, config)
    assert result.counts.damaged == 0 and result.counts.clock_steps == []
    lost = result.counts.lost_samples
    assert 195 <= lost <= 210
    assert result.counts.processed + lost == pytest.approx(reference.counts.processed, abs=2)


def _frame_of(line: str) -> can.Message:
    """The frame of a candump line (its id and data)."""
    arbitration_id, data = line.split()[2].split("#")
    return can.Message(
        arbitration_id=int(arbitration_id, 16),
        is_extended_id=len(arbitration_id) > 3,
        data=bytes.fromhex(data),
    )


def _with_counter(line: str, codec: Any, counter: Callable[[int], int]) -> str:
    """A candump line of a PME1R feedback frame with its counter ``counter(old)``."""
    stamp, channel, body, *direction = line.split()
    arbitration_id = body.split("#")[0]
    _, signals = codec.decode(_frame_of(line))
    signals["Counter"] = counter(int(signals["Counter"]))
    data = codec.encode("PME1R_Feedback", signals).data.hex().upper()
    return " ".join([stamp, channel, f"{arbitration_id}#{data}", *direction]) + "\n"


@pytest.mark.parametrize("shift", [100, -50])
def test_a_drive_whose_counter_starts_again_is_taken_up_as_a_segment_of_its_own(
    live_run: Path, tmp_path: Path, shift: int
) -> None:
    """Halfway the drive's 8-bit sample counter starts again ``shift`` samples ahead of or behind
    where it was (a restart of the drive, or two runs' logs joined), the stamps running on: after
    RESTART_SAMPLES samples in a row the counter is taken up, and the rest is a segment of its own
    (before: every later feedback frame rejected as damaged, or older ones counted repeated, the
    log's second half lost)."""
    codec = PME1RCodec(1)
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    half = len(lines) // 2
    feedback = [i for i, line in enumerate(lines) if " 181#" in line and i >= half]
    joined = list(lines)
    for index in feedback:
        joined[index] = _with_counter(joined[index], codec, lambda counter: (counter + shift) % 256)
    restarted = tmp_path / "can.log"
    restarted.write_text("".join(joined))
    shutil.copy(live_run / "config.yaml", tmp_path / "config.yaml")
    config = load_config(live_run / "config.yaml", RunConfig)
    reference, result = replay_log(live_run / "can.log", config), replay_log(restarted, config)
    taken_up = feedback[RESTART_SAMPLES - 1]
    assert result.counts.counter_restarts == [
        f"{restarted}:{taken_up + 1}: the drive's sample counter started again (a restart of the"
        " drive, or logs of two runs joined), taken up once its samples in a row told it from"
        " corrupted frames (those before, counted damaged or repeated); what follows is a segment of"
        " its own"
    ]
    # ahead: frames the counter so far cannot take (damage); behind: older samples (repeated)
    before = result.counts.damaged if shift > 0 else result.counts.repeated_samples
    assert before == RESTART_SAMPLES - 1
    first, second = result.segments
    assert second.begins == "after a restart"
    assert result.counts.processed == first.processed  # the result is the first segment's
    together = first.processed + second.processed
    assert together == pytest.approx(reference.counts.processed - RESTART_SAMPLES, abs=2)
    done = run_cli("replay", str(restarted), "--out", str(tmp_path / "out"), timeout=120)
    assert done.returncode == 0, done.stderr
    assert result.counts.counter_restarts[0] in done.stdout
    assert "segment 2 (after a restart, " in done.stdout
    (run_dir,) = (tmp_path / "out").iterdir()
    recorded = json.loads((run_dir / "run.json").read_text())
    assert recorded["counter_restarts"] == result.counts.counter_restarts


def test_a_corrupted_counter_in_a_few_frames_is_no_restart(live_run: Path, tmp_path: Path) -> None:
    """RESTART_SAMPLES - 1 feedback frames in a row with counters of their own, then the drive's
    again: those frames are damage, and the counter goes on as before (no restart, one segment)."""
    codec = PME1RCodec(1)
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    feedback = [i for i, line in enumerate(lines) if " 181#" in line and i >= len(lines) // 2]
    for index in feedback[: RESTART_SAMPLES - 1]:
        lines[index] = _with_counter(lines[index], codec, lambda counter: (counter + 100) % 256)
    corrupted = tmp_path / "can.log"
    corrupted.write_text("".join(lines))
    result = replay_log(corrupted, load_config(live_run / "config.yaml", RunConfig))
    assert result.counts.counter_restarts == [] and len(result.segments) == 1
    assert result.counts.damaged == RESTART_SAMPLES - 1


def test_the_printed_verdict_is_identified_yamls_with_the_model_check(tmp_path: Path) -> None:
    """A 20 s log (the demo's physics, written by python-can) whose model check, at low
    thresholds, finds terms the model lacks: the summary prints identified.yaml's verdict and the
    check's lines, as the live run does (before: the convergence verdict alone)."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 20.0, 2)
    check = "identification.model_check"
    done = run_cli(
        "replay",
        str(tmp_path / "can.log"),
        "--config",
        str(DEMO),
        "--out",
        str(tmp_path / "out"),
        "--set",
        f"{check}.min_share=0.02",
        "--set",
        f"{check}.min_effect=0.001",
        "--set",
        f"{check}.alpha=0.4",
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    (run_dir,) = (tmp_path / "out").iterdir()
    identified = yaml.safe_load((run_dir / "identified.yaml").read_text())
    assert identified["verdict"] == "model mismatch" != identified["convergence"]["verdict"]
    summary = done.stdout.splitlines()
    assert summary[1].endswith("(model mismatch, 95% intervals)"), summary
    # the 20 s the log spans, not the check's 60 s window
    assert summary[2] == "  model check: model mismatch over the last 20 s"


def test_a_request_the_service_sent_is_not_damage(tmp_path: Path) -> None:
    """A real run of the ODrive config against its emulator: the service's Get_Version request is
    recorded as a remote frame (before, without its RTR flag, as a frame of no data) and counted
    as a request, not as a damaged frame."""
    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    emulator = yaml.safe_load((CONFIGS / "emulator" / "odrive.yaml").read_text())
    document["drive"]["node_id"] = emulator["node_id"]
    document["bus"] = {"interface": "virtual", "channel": unique_channel("odrive-replay")}
    document["emulator"] = {"config": str(CONFIGS / "emulator" / "odrive.yaml")}
    config = tmp_path / "odrive.yaml"
    config.write_text(yaml.safe_dump(document))
    ran = run_cli("run", str(config), "--duration", "3", "--out", str(tmp_path / "runs"))
    assert ran.returncode == 0, ran.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert " 060#R T\n" in (run_dir / "can.log").read_text()  # Get_Version, as recorded
    done = run_cli("replay", str(run_dir / "can.log"), "--out", str(tmp_path / "out"))
    assert done.returncode == 0, done.stderr
    assert "damaged" not in done.stdout and "remote requests (RTR) counted" in done.stdout


def test_another_node_s_frame_out_of_order_is_counted_and_times_nothing(
    live_run: Path, tmp_path: Path
) -> None:
    """One frame of node 2 stamped 31 s early in the middle of node 1's log: counted as foreign,
    and the same result as without it (before: taken for a host clock step, and the frames after
    it rejected as damaged)."""
    lines = (live_run / "can.log").read_text().splitlines(keepends=True)
    half = len(lines) // 2
    channel = lines[half].split()[1]
    stray = f"({_stamp(lines[half]) - 31.0:.6f}) {channel} 182#0000000011000801 R\n"
    edited = tmp_path / "can.log"
    edited.write_text("".join(lines[:half] + [stray] + lines[half:]))
    config = load_config(live_run / "config.yaml", RunConfig)
    reference, result = replay_log(live_run / "can.log", config), replay_log(edited, config)
    assert result.counts.foreign_frames == reference.counts.foreign_frames + 1
    assert result.counts.damaged == 0 and result.counts.clock_steps == []
    assert np.array_equal(result.t, reference.t)
    assert np.array_equal(result.theta_hat, reference.theta_hat)


# -- logs from other tools: clock steps, periods, copies, cut binary files ---------------------


def _rewritten(
    source: Path, target: Path, edit: Callable[[int, can.Message], list[can.Message]]
) -> None:
    """``target`` (its format by its suffix) holds ``edit(index, frame)`` for every frame of
    ``source``, read and written by python-can."""
    with can.Logger(str(target)) as writer:
        for index, message in enumerate(can.LogReader(str(source))):
            for frame in edit(index, message):
                writer.on_message_received(frame)


def _shifted(message: can.Message, seconds: float) -> can.Message:
    moved = copy.copy(message)
    moved.timestamp += seconds
    return moved


@pytest.mark.parametrize("step_s", [-0.3, -5.0])
def test_a_clock_step_back_at_a_sent_frame_leaves_every_sample_as_it_was(
    tmp_path: Path, step_s: float
) -> None:
    """The host's clock steps back by ``step_s`` halfway, first seen at a command frame (an NTP
    step is a few tenths of a second): the drive's counter runs on, the step is taken out, and
    every estimate is the unstepped log's. Before, the sample after the step kept its own stamp
    unstepped-back (only its reception time was corrected), and a step of less than a second
    moved the commands' latencies from there on: q -0.073 for -0.117 on this log."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 20.0, 2)
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    half = next(i for i in range(len(frames) // 2, len(frames)) if not frames[i].is_rx)
    stepped = tmp_path / "stepped.log"
    _rewritten(
        tmp_path / "can.log",
        stepped,
        lambda index, message: [_shifted(message, step_s if index >= half else 0.0)],
    )
    config = load_config(DEMO, RunConfig)
    reference, result = replay_log(tmp_path / "can.log", config), replay_log(stepped, config)
    assert result.counts.clock_steps == [
        f"{stepped}:{half + 1}: bus timestamps jump by {step_s:.1f} s and the drive's sample"
        " counter runs on: a host clock step, taken out"
    ]
    assert np.array_equal(result.t, reference.t)
    assert np.allclose(result.theta_hat, reference.theta_hat, rtol=0, atol=1e-9)


def test_a_config_whose_sample_period_is_not_the_log_s_is_one_line(tmp_path: Path) -> None:
    """A 100 Hz log replayed with a config of a 50 Hz drive (``--config`` of another drive): the
    bus stamps put its samples 10 ms apart, the config 20 ms, so every interval would be twice
    too long; one line names both and the fix, exit 1 (before: exit 0, b 6.9 for 24.6, the model
    check blaming a resonance)."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 10.0, 2)
    done = run_cli(
        "replay",
        str(tmp_path / "can.log"),
        "--config",
        str(DEMO),
        "--set",
        "drive.sample_period_s=0.02",
        "--out",
        str(tmp_path / "out"),
        timeout=120,
    )
    assert done.returncode == 1 and not (tmp_path / "out").exists()
    assert done.stderr.splitlines() == [
        f"pieso-hil: replay stopped: {tmp_path / 'can.log'}: the drive's samples are 10 ms apart"
        " by the bus timestamps (the median of 999), but drive.sample_period_s is 20 ms: the"
        " config is not this log's drive (every interval would be off by a factor 0.5); give the"
        " drive's period (--set drive.sample_period_s=0.01)"
    ]


def test_every_frame_recorded_twice_replays_as_the_log_recorded_once(tmp_path: Path) -> None:
    """Each frame written twice with its stamp (a logger listening twice, two logs merged): the
    copies are counted and skipped, and the estimates are the log's own (before: each command's
    copy was a command of its own, held for no time, which moved every estimate, b 0.5 % on a
    live log, and the feedback's copies were counted as repeated samples, unsaid)."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 10.0, 3)
    twice = tmp_path / "twice" / "can.log"
    twice.parent.mkdir()
    _rewritten(tmp_path / "can.log", twice, lambda index, message: [message, message])
    config = load_config(DEMO, RunConfig)
    reference, result = replay_log(tmp_path / "can.log", config), replay_log(twice, config)
    assert result.counts.duplicate_frames == result.counts.frames // 2
    assert result.counts.repeated_samples == result.counts.damaged == 0
    assert np.array_equal(result.t, reference.t)
    assert np.array_equal(result.theta_hat, reference.theta_hat)
    done = run_cli(
        "replay", str(twice), "--config", str(DEMO), "--out", str(tmp_path / "out"), timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert (
        f"  {result.counts.duplicate_frames} duplicate frames skipped (the frame before recorded"
        " again, the same stamp)"
    ) in done.stdout.splitlines()


def test_a_blf_log_cut_off_or_without_its_header_is_named_never_a_traceback(
    tmp_path: Path,
) -> None:
    """A BLF log (python-can's writer) cut at half its bytes, as a full disk or a copy broken
    off leaves it: python-can's reader ends silently where the bytes do, so its header's file
    size tells it; the frames before replay, the cut is one damaged frame, or stops the replay
    with ``--on-error stop``. Cut inside its header, or empty: one line, exit 1 (before: a
    half log replayed without a word; a traceback of struct.error)."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 10.0, 2)
    whole = tmp_path / "whole.blf"
    _rewritten(tmp_path / "can.log", whole, lambda index, message: [message])
    data = whole.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    config = load_config(DEMO, RunConfig)
    result = replay_log(cut, config)
    assert 0 < result.counts.processed < replay_log(whole, config).counts.processed
    assert result.counts.damaged == 1
    assert result.counts.errors == [
        f"{cut}:#{result.counts.frames + 1}: the file ends after {len(data) // 2} of the"
        f" {len(data)} bytes its header records (cut off): the frames after that are lost"
    ]
    with pytest.raises(ReplayError, match="its header records"):
        replay_log(cut, config, on_error="stop")
    header, empty = tmp_path / "header.blf", tmp_path / "empty.blf"
    header.write_bytes(data[:50])
    empty.write_bytes(b"")
    for path, reason in (
        (header, "not a readable .blf log, its header cut or of another format (error: "),
        (empty, "empty: no CAN frame in it"),
    ):
        done = run_cli("replay", str(path), "--config", str(DEMO), "--out", str(tmp_path / "out"))
        assert done.returncode == 1 and "Traceback" not in done.stderr
        (line,) = done.stderr.splitlines()
        assert line.startswith(f"pieso-hil: replay stopped: {path}: {reason}"), line


def test_an_out_folder_that_cannot_be_made_is_named_before_the_log_is_replayed(
    small_log: Path, tmp_path: Path
) -> None:
    """The --out the user gave is named, not results.dir; and the check comes first: a log that
    would stop the replay (empty) is not read, so a long log's replay is not lost at its end."""
    (tmp_path / "a-file").write_text("")
    out = tmp_path / "a-file" / "out"
    empty = tmp_path / "empty" / "can.log"
    empty.parent.mkdir()
    empty.write_text("")
    shutil.copy(small_log.parent / "config.yaml", empty.parent / "config.yaml")
    for log in (small_log, empty):
        done = run_cli("replay", str(log), "--out", str(out))
        assert done.returncode == 4 and "Traceback" not in done.stderr, done.stderr
        assert done.stderr.strip() == (
            f"pieso-hil: --out {out}: cannot create a run folder (Not a directory)"
        )
    # a batch: one line per log, with the same reason
    done = run_cli("replay", str(small_log), str(empty), "--out", str(out))
    assert done.returncode == 4, done.stdout + done.stderr
    assert (done.stdout + done.stderr).count(f"--out {out}: cannot create a run folder") == 2


def test_a_csv_window_pairs_its_first_intervals_with_the_rows_before_it(tmp_path: Path) -> None:
    """One period of input delay, a window from the fourth row: the first interval held the
    command of the row before the window's first, not zero (until 2026-12-25 the rows before the
    window were skipped unseen)."""
    rows = ["t,u,position"] + [f"{k * 0.01:.2f},{0.1 * (k + 1):.1f},0.0" for k in range(8)]
    (tmp_path / "samples.csv").write_text("\n".join(rows) + "\n")
    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"input_delay_ticks": 1})}
    )
    result = replay_csv(tmp_path / "samples.csv", config, window=(0.03, None))
    held = result.pipeline.identification._window.read()[:, 1]
    # rows 3.. taken: row 4's interval held row 2's u (0.3), row 5's row 3's (0.4), ...
    assert held[1:4] == pytest.approx([0.3, 0.4, 0.5])


def test_a_window_pairs_each_interval_with_the_command_the_whole_log_s_replay_does(
    tmp_path: Path,
) -> None:
    """Two periods of input delay, a window from 1 s: every interval the window takes holds the
    input the whole log's replay gives the same interval, its first two too: the samples before
    the window count their periods (the first version of the pairing by periods, 4d84059, paired
    those two with zero)."""
    from bench.replay_throughput import write_log

    write_log(tmp_path / "can.log", 3.0, seed=2)
    config = load_config(DEMO, RunConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"input_delay_ticks": 2})}
    )
    whole = replay_log(tmp_path / "can.log", config).pipeline.identification._window.read()
    window = replay_log(tmp_path / "can.log", config, window=(1.0, None))
    part = window.pipeline.identification._window.read()
    held_at = dict(zip(whole[:, 0], whole[:, 1]))
    assert len(part) > 100 and part[0, 0] == pytest.approx(1.0)
    # the same commands; the latency blends differ by the sample dating's shorter history
    assert part[1:, 1] == pytest.approx([held_at[t] for t in part[1:, 0]], abs=1e-3)
