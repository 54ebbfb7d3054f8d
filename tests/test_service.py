"""``pieso-hil run``: the 100 Hz service against the emulator, as a user runs it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from pieso_hil.config import RunConfig, load_config
from pieso_hil.offline.emulated import identify_offline
from sim.config import load_emulator_config

from .conftest import CONFIGS, LONG_RUN_WATCHDOG_S, demo_config, long_run, run_cli
from .emulator_helpers import unique_channel
from .test_remote import emulator_process, remote_server

DEMO = CONFIGS / "pme1r_demo.yaml"


def _config(
    tmp_path: Path, tolerant: bool = True, long_run_lane: bool = False, **sections: dict
) -> Path:
    return demo_config(
        tmp_path, unique_channel("svc"), tolerant, long_run_lane=long_run_lane, **sections
    )


def _results(root: Path) -> tuple[dict, dict]:
    (run_dir,) = [p for p in root.iterdir() if p.is_dir()]
    return yaml.safe_load((run_dir / "identified.yaml").read_text()), json.loads(
        (run_dir / "run.json").read_text()
    )


def _relative_error(identified: dict) -> float:
    values = np.array([identified["parameters"][n]["value"] for n in identified["parameter_names"]])
    true = np.array(
        [identified["parameters"][n]["emulator_true"] for n in identified["parameter_names"]]
    )
    return float(np.linalg.norm(values - true) / np.linalg.norm(true))


def _assert_motor_left_safe(run: dict) -> None:
    emulator = run["emulator"]
    assert emulator["last_command"] == 0.0 and not emulator["enabled"]
    assert emulator["commands_flagged"] == 0


def _demo_run(folder: Path) -> tuple[subprocess.CompletedProcess[str], Path]:
    return run_cli(
        "run",
        str(_config(folder, long_run_lane=True)),
        "--duration",
        "60",
        "--out",
        str(folder / "runs"),
        timeout=180,
    ), folder


@pytest.mark.slow
@long_run(_demo_run)
def test_demo_run_identifies_b_d_q_within_5_percent_in_60_s(
    long_run_result: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    done, folder = long_run_result
    assert done.returncode == 0, done.stderr
    identified, run = _results(folder / "runs")
    assert _relative_error(identified) <= 0.05
    assert run["loop"]["ticks"] == 6000  # absolute deadlines: no drift
    assert run["loop"]["ticks_run"] + run["loop"]["missed_deadlines"] == 6000
    assert run["reason"] == "completed" and run["fault"] is None
    assert run["samples"]["processed"] > 5900 and run["samples"]["non_positive_dt"] == 0
    _assert_motor_left_safe(run)
    assert "emulator true" in done.stdout and "results:" in done.stdout
    assert identified["validation"]["velocity_fit_percent"] > 50.0


def _remote_run(folder: Path) -> tuple[subprocess.CompletedProcess[str], dict, dict, Path]:
    """30 s against pieso-sim over python-can-remote: the run, pieso-sim's started and final lines."""
    with (
        remote_server(folder) as address,
        # three processes and the bus server share the 2 cores beside the suite: both watchdogs
        # (not this test's subject) get the long-run lane's
        emulator_process(
            folder, address, timing={"watchdog_timeout": LONG_RUN_WATCHDOG_S}
        ) as emulator,
    ):
        started = json.loads(emulator.stdout.readline())
        config = _config(
            folder, long_run_lane=True, bus={"interface": "remote", "channel": address}
        )
        document = yaml.safe_load(config.read_text())
        del document["emulator"], document["bus"]["channel"]
        document["bus"] = {"interface": "remote", "channel": address}
        config.write_text(yaml.safe_dump(document))
        done = run_cli(
            "run", str(config), "--duration", "30", "--out", str(folder / "runs"), timeout=120
        )
        assert done.returncode == 0, done.stderr
        os.kill(emulator.pid, signal.SIGTERM)
        final = json.loads(emulator.communicate(timeout=20)[0].strip().splitlines()[-1])
    return done, started, final, folder


@pytest.mark.slow
@long_run(_remote_run)
def test_the_same_against_the_emulator_process_over_python_can_remote(
    long_run_result: tuple[subprocess.CompletedProcess[str], dict, dict, Path],
) -> None:
    """The emulator in a process of its own, the bus across processes: 30 s (the 60 s figure is the
    in-process demo's above; here the transport is under test, the estimate only for sanity)."""
    done, started, final, folder = long_run_result
    identified, run = _results(folder / "runs")
    true = np.array(started["true_parameters"])
    values = np.array([identified["parameters"][n]["value"] for n in identified["parameter_names"]])
    assert np.linalg.norm(values - true) / np.linalg.norm(true) <= 0.08
    assert run["loop"]["ticks"] == 3000 and run["samples"]["non_positive_dt"] == 0
    stats = final.get("stats", final)
    assert stats["last_command"] == 0.0 and not stats["enabled"] and stats["commands_flagged"] == 0


@pytest.mark.slow
def test_default_adaptation_never_diverges_and_ends_within_3_percent() -> None:
    """Simulated time, the emulator's physics (flexible link, quantised encoder), 8 step sequences."""
    config = load_config(DEMO, RunConfig)
    params = load_emulator_config(CONFIGS / "emulator" / "pme1r.yaml").plant
    worst = 0.0
    for amplitude in (0.1, 0.4, 1.0):
        for seed in range(8):
            excitation = config.excitation.model_copy(update={"amplitude": amplitude, "seed": seed})
            result = identify_offline(
                config.model_copy(update={"excitation": excitation}), params, 120.0, seed=seed
            )
            assert result.diverged_at is None, (amplitude, seed)
            worst = max(worst, result.relative_error())
            assert result.relative_error() <= 0.03, (amplitude, seed, result.theta_hat[-1])
    assert worst > 0.0


@pytest.mark.slow
def test_the_papers_law_with_table_5_gains_diverges_at_1_volt() -> None:
    """The known fact behind the default: Lemma 1's gain condition fails once the signals grow."""
    config = load_config(DEMO, RunConfig)
    observer = config.observer.model_copy(update={"adaptation": "gradient", "bandwidth": 5.0})
    excitation = config.excitation.model_copy(update={"amplitude": 1.0})
    params = load_emulator_config(CONFIGS / "emulator" / "pme1r.yaml").plant
    result = identify_offline(
        config.model_copy(update={"observer": observer, "excitation": excitation}), params, 60.0
    )
    assert result.diverged_at is not None


@pytest.mark.parametrize(
    ("section", "values", "message"),
    [
        (
            "drive",
            {"input_limit": 24.0},
            "drive.input_limit: 24 V exceeds the pme1r drive's range of 10 V",
        ),
        (
            "safety",
            {"max_command": 12.0},
            "safety.max_command: 12 V exceeds drive.input_limit 10 V",
        ),
        (
            "excitation",
            {"amplitude": 3.0},
            "excitation.amplitude: 3 V exceeds safety.max_command 2 V",
        ),
    ],
)
def test_limits_beyond_the_drive_are_refused_before_the_bus_opens(
    tmp_path: Path, section: str, values: dict, message: str
) -> None:
    config = _config(tmp_path, **{section: values})
    document = yaml.safe_load(config.read_text())
    del document["emulator"]
    document["bus"] = {
        "interface": "socketcan",
        "channel": "can-that-does-not-exist",
    }  # opening it would fail
    config.write_text(yaml.safe_dump(document))
    done = run_cli("run", str(config), "--out", str(tmp_path / "runs"), timeout=30)
    assert done.returncode == 3 and "Traceback" not in done.stderr
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def _odrive_run(folder: Path) -> tuple[subprocess.CompletedProcess[str], Path]:
    path = demo_config(folder, unique_channel("odrive"), protocol="odrive", long_run_lane=True)
    return run_cli(
        "run", str(path), "--duration", "30", "--out", str(folder / "runs"), timeout=90
    ), folder


@long_run(_odrive_run)
def test_odrive_run_against_the_emulators_odrive_personality(
    long_run_result: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    """CANSimple end to end: torque input in Nm, rev converted at the edge, IDLE on exit."""
    done, folder = long_run_result
    assert done.returncode == 0, done.stderr
    identified, run = _results(folder / "runs")
    assert identified["input"]["unit"] == "Nm"
    assert identified["parameters"]["b"]["unit"] == "rad/s^2/Nm"
    assert identified["parameters"]["b"]["emulator_true"] == pytest.approx(1000.0)
    assert _relative_error(identified) <= 0.10
    assert run["loop"]["ticks"] == 3000
    # the emulated 0.6 drive sends Get_Torques: the observer took the torque it reported applying
    samples = run["samples"]
    assert samples["drive_reported_input"] >= 0.9 * samples["processed"], samples
    _assert_motor_left_safe(run)


def test_the_results_writer_writes_each_part_right_after_a_tick_ends() -> None:
    """The writer shares the interpreter with the loop: each part (a drive's files) waits for the
    loop's cue that a tick ended, so it runs while the loop sleeps, not while it ticks."""
    import threading

    from pieso_hil.runtime.documents import PeriodicWriter

    log: list[str] = []
    first_round = threading.Event()

    class Cue:
        """The loop's tick_ended, as the writer uses it: each wait is one tick's end."""

        def clear(self) -> None:
            log.append("clear")

        def wait(self, timeout: float) -> bool:
            log.append("tick ended")
            return True

    def parts() -> list[object]:
        return [
            lambda: log.append("drive a"),
            lambda: log.append("drive b"),
            lambda: (log.append("run"), first_round.set()),
        ]

    writer = PeriodicWriter(parts, 0.001, Cue())  # type: ignore[arg-type]
    writer.start()
    try:
        assert first_round.wait(30.0)
    finally:
        writer.stop()
    expected = ["clear", "tick ended", "drive a", "clear", "tick ended", "drive b"]
    assert log[:9] == [*expected, "clear", "tick ended", "run"]
    assert writer.parts_written >= 3 and writer.failures == 0


def test_a_forced_status_line_into_a_file_ends_its_last_row_before_the_summary(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``status_line: on`` with stdout a file: rich ended its last render without a newline, and
    the run's summary was glued onto the last status row."""
    from types import SimpleNamespace

    from pieso_hil.runtime.clock import LoopStats
    from pieso_hil.runtime.status import StatusLine

    axis = SimpleNamespace(name="j1", latest=None, stopped=None, zero_sent_at_stop=None)
    service = SimpleNamespace(clock=SimpleNamespace(stats=LoopStats(period_s=0.01)), axes=[axis])
    status = StatusLine("on", rate_hz=50.0)
    status.start(service)
    status.stop()
    print("j1: completed after 0 ticks")
    out = capsys.readouterr().out
    assert out.endswith("waiting for feedback\nj1: completed after 0 ticks\n"), repr(out[-120:])
