"""Batch replay: a folder, a glob or several logs; each log's result is its single replay's; a bad
log is one line among good ones; nothing to replay is one line; the validation's exact model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from bench.replay_throughput import write_log
from pieso_hil import cli
from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.identified_model import IdentifiedModel
from pieso_hil.exit_codes import ExitCode
from pieso_hil.offline.batch import BatchOptions, find_logs, replay_many
from pieso_hil.offline.replay import replay_log

from .conftest import CONFIGS, demo_config, run_cli
from .emulator_helpers import unique_channel


@pytest.fixture(scope="module")
def results_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A results root as runs leave it: one real 3 s run of the demo and two written logs (4 s,
    6 s, other seeds), each in its folder beside its config.yaml."""
    root = tmp_path_factory.mktemp("batch")
    config = demo_config(root, unique_channel("batch"))
    done = run_cli("run", str(config), "--duration", "3", "--out", str(root / "runs"), timeout=120)
    assert done.returncode == 0, done.stderr
    for seconds, seed in ((4.0, 2), (6.0, 3)):
        folder = root / "runs" / f"written-{seed}"
        folder.mkdir()
        shutil.copy(CONFIGS / "pme1r_demo.yaml", folder / "config.yaml")
        write_log(folder / "can.log", seconds, seed)
    return root / "runs"


def _results(out: Path) -> dict[str, tuple[bytes, bytes]]:
    """Each replay folder's trajectory.csv and identified.yaml, by the log it replayed."""
    found = {}
    for run in out.iterdir():
        source = yaml.safe_load((run / "run.json").read_text())["replay_of"]
        found[str(Path(source).resolve())] = (
            (run / "trajectory.csv").read_bytes(),
            (run / "identified.yaml").read_bytes(),
        )
    return found


def test_a_folder_replays_every_log_as_its_single_replay_does(
    results_root: Path, tmp_path: Path
) -> None:
    logs = sorted(results_root.rglob("can.log"))
    assert len(logs) == 3
    done = run_cli("replay", str(results_root), "--out", str(tmp_path / "pool"), "--jobs", "2")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("3 of 3 logs replayed: ")
    assert [line.split(":")[0] for line in lines[:3]] == [str(log) for log in logs]
    for log in logs:
        single = run_cli("replay", str(log), "--out", str(tmp_path / "single"))
        assert single.returncode == 0, single.stderr
    # bit for bit: the trajectory of every sample and the identified document
    pooled = _results(tmp_path / "pool")
    assert pooled == _results(tmp_path / "single") and len(pooled) == 3
    # in this process (--jobs 1) the same again
    outcomes = replay_many(logs, BatchOptions(out=tmp_path / "here"), jobs=1)
    assert all(outcome.ok for outcome in outcomes)
    assert _results(tmp_path / "here") == pooled


def test_a_damaged_log_and_one_without_config_are_a_line_each_and_the_others_go_on(
    results_root: Path, tmp_path: Path
) -> None:
    root = tmp_path / "root"
    shutil.copytree(results_root, root)
    good = sorted(root.rglob("can.log"))
    damaged = root / "damaged" / "can.log"
    damaged.parent.mkdir()
    shutil.copy(CONFIGS / "pme1r_demo.yaml", damaged.parent / "config.yaml")
    damaged.write_text("(0.000000) vcan0 12#0102 R\nnot a frame\n" * 3)
    orphan = root / "orphan" / "can.log"
    orphan.parent.mkdir()
    shutil.copy(good[0], orphan)
    done = run_cli("replay", str(root), "--out", str(tmp_path / "out"))
    assert done.returncode == ExitCode.FAILURE, done.stderr
    errors = done.stderr.strip().splitlines()
    assert len(errors) == 2
    assert errors[0].startswith(f"pieso-hil: {damaged}: replay stopped: ")
    assert errors[1].startswith(f"pieso-hil: {orphan}: config error: ")
    lines = done.stdout.strip().splitlines()
    assert lines[-1].startswith("3 of 5 logs replayed: ") and lines[-1].endswith("; 2 failed")
    assert len(list((tmp_path / "out").iterdir())) == 3


def test_nothing_to_replay_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "trajectory.csv").write_text("t\n")  # a result, not a log
    done = run_cli("replay", str(tmp_path / "empty"))
    assert done.returncode == ExitCode.USAGE
    assert done.stderr.strip().splitlines() == [
        f"pieso-hil: replay: {tmp_path / 'empty'}: no log (.asc, .blf, .csv, .log) in this folder"
    ]
    done = run_cli("replay", str(tmp_path / "*" / "can.log"))
    assert done.returncode == ExitCode.USAGE
    assert done.stderr.strip().splitlines() == [
        f"pieso-hil: replay: {tmp_path / '*' / 'can.log'}: no log matches"
    ]


def test_a_glob_and_a_list_name_the_same_logs_once(results_root: Path) -> None:
    logs = sorted(results_root.rglob("can.log"))
    assert find_logs([str(results_root / "**" / "*.log")]) == logs
    assert find_logs([str(logs[1]), str(results_root), str(logs[1])]) == [logs[1], logs[0], logs[2]]


def test_a_database_it_cannot_use_is_one_config_line_before_anything_replays(
    results_root: Path, tmp_path: Path
) -> None:
    db = tmp_path / "not-a-database.sqlite3"
    db.write_bytes(b"this is not SQLite" * 100)
    out = tmp_path / "out"
    done = run_cli("replay", str(results_root), "--out", str(out), "--registry", str(db))
    assert done.returncode == ExitCode.CONFIG, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    assert done.stderr.startswith(f"pieso-hil: config error: --registry {db}: ")
    assert not out.exists()


def test_the_registry_gets_every_replayed_folder(
    results_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from pieso_hil.registry.store import Registry

    db, out = tmp_path / "fleet.sqlite3", tmp_path / "out"
    argv = ["replay", str(results_root), "--out", str(out), "--jobs", "1"]
    assert cli.main([*argv, "--registry", str(db)]) == ExitCode.OK
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    summary = capsys.readouterr().out.splitlines()[-1]
    assert summary == f"registry {db}: {len(folders)} stored, 0 already there, 0 refused"
    with Registry(db, read_only=True) as registry:
        runs = registry.runs()
    assert len(runs) == len(folders) > 1
    assert {run["registry"]["source"] for run in runs} == {"replay"}
    # the drive's identity from the replay's config; the host and the times of the recorded run
    # where its run.json is beside the log (the real run's), none where it is not (written logs)
    (recorded_json,) = [p for p in results_root.glob("*/run.json") if "written" not in str(p)]
    recorded = json.loads(recorded_json.read_text())
    by_id = {run["run_id"]: run for run in runs}
    for folder in folders:
        replayed = json.loads((folder / "run.json").read_text())
        record = by_id[replayed["run_id"]]
        assert record["drive"]["model"] == "PME1R" and record["drive"]["protocol"] == "pme1r"
        assert record["config_sha256"] is not None and record["reason"] == "replayed"
        if Path(replayed["replay_of"]).parent == recorded_json.parent:
            assert replayed["replay_of_run_id"] == recorded["run_id"]
            assert (record["host"], record["started_utc"], record["ended_utc"]) == (
                recorded["host"],
                recorded["started_utc"],
                recorded["ended_utc"],
            )
        else:
            assert record["started_utc"] is None and record["host"] is None
    # the same logs replayed the same way again: the same records, stored once
    again = tmp_path / "again"
    argv = ["replay", str(results_root), "--out", str(again), "--jobs", "1"]
    assert cli.main([*argv, "--registry", str(db)]) == ExitCode.OK
    with Registry(db, read_only=True) as registry:
        assert len(registry.runs()) == len(runs)
    summary = capsys.readouterr().out.splitlines()[-1]
    assert summary == f"registry {db}: 0 stored, {len(folders)} already there, 0 refused"


def test_one_log_replayed_into_the_registry_says_what_became_of_its_record(
    results_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One log named (replayed in full, not as a batch) with ``--registry``: the summary's last
    line is the registry's, stored, then already there (before: nothing said either)."""
    log = next(p for p in sorted(results_root.rglob("can.log")) if "written-2" in str(p))
    db, out = tmp_path / "fleet.sqlite3", str(tmp_path / "out")
    for stored in (1, 0):
        assert cli.main(["replay", str(log), "--out", out, "--registry", str(db)]) == ExitCode.OK
        summary = capsys.readouterr().out.splitlines()[-1]
        assert summary == f"  registry {db}: {stored} stored, {1 - stored} already there, 0 refused"


def test_a_replay_with_another_drive_identity_is_another_record(
    results_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The run id covers the replay's config: the same log with another model and serial is a
    record of its own, found by ``compare --model``; the same replay again is stored once
    (before: "0 stored, 1 already there", the record without model or serial)."""
    from pieso_hil.registry.store import Registry

    folder = results_root / "written-2"  # a folder: a batch of one log, with the registry's total
    db, out = tmp_path / "fleet.sqlite3", str(tmp_path / "out")
    identity = ["--set", "drive.model=PME1R-X", "--set", "drive.serial=PME1R-X-1003"]
    for extra, stored in (([], 1), (identity, 1), (identity, 0)):
        argv = ["replay", str(folder), "--out", out, "--registry", str(db), *extra]
        assert cli.main(argv) == ExitCode.OK
        summary = capsys.readouterr().out.splitlines()[-1]
        assert summary == f"registry {db}: {stored} stored, {1 - stored} already there, 0 refused"
    with Registry(db, read_only=True) as registry:
        runs = registry.runs()
    assert len(runs) == 2
    assert sorted((run["drive"]["model"], run["drive"]["serial"]) for run in runs) == [
        ("PME1R", None),
        ("PME1R-X", "PME1R-X-1003"),
    ]


def test_the_validation_equals_the_pure_python_rk4_it_replaced(
    results_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On the real run's log: the fit the validation reports, the drive model advanced exactly by
    the matrix exponential (core/identified_model.py), equals RK4 on 1 ms substeps, the validation
    before it, within 1e-9 percentage points (measured on a 60 s log: 2e-13 and 2e-12)."""
    (log,) = [p for p in results_root.rglob("can.log") if "written" not in p.parent.name]
    config = load_config(log.parent / "config.yaml", RunConfig)
    ident = replay_log(log, config).pipeline.identification
    regressor = ident.observer.regressor
    exact = ident.validation(regressor)
    assert exact["samples"] > 200 and exact["velocity_fit_percent"] is not None
    assert IdentifiedModel(regressor, 2, 0.0, ident.observer.theta_hat).linear
    with monkeypatch.context() as patch:  # the model taken as non-linear: RK4 on 1 ms substeps
        patch.setattr(IdentifiedModel, "_affine_form", lambda self: None)
        rk4 = ident.validation(regressor)
    for key in ("velocity_fit_percent", "position_fit_percent"):
        assert exact[key] == pytest.approx(rk4[key], abs=1e-9)


def test_a_batch_refuses_a_dashboard_and_no_workers(results_root: Path, tmp_path: Path) -> None:
    for extra, expected in (
        (["--rerun", "save"], "--rerun: a dashboard shows one log"),
        (["--jobs", "0"], "--jobs: must be at least 1, got 0"),
    ):
        done = run_cli("replay", str(results_root), "--out", str(tmp_path), *extra)
        assert done.returncode == ExitCode.CONFIG
        assert done.stderr.startswith(f"pieso-hil: config error: {expected}"), done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_what_cannot_be_replayed_says_why_in_one_line(
    results_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing file, an empty or inverted window, a window past the log's end, a file of no
    readable frame, an empty file, a bad --set: each one line that names the cause (before: "no
    config beside the log", "no feedback sample", "no command frame", the config file blamed)."""
    log = next(p for p in sorted(results_root.rglob("can.log")) if "written-2" in str(p))  # 4 s
    garbage, empty = tmp_path / "garbage" / "can.log", tmp_path / "empty" / "can.log"
    for bad in (garbage, empty):
        bad.parent.mkdir()
        shutil.copy(log.parent / "config.yaml", bad.parent / "config.yaml")
    garbage.write_text("".join(f"garbage line {i} that is no frame\n" for i in range(40)))
    empty.write_text("")
    out = str(tmp_path / "out")
    cases = [
        (
            [str(tmp_path / "nowhere.log")],
            ExitCode.USAGE,
            f"replay: {tmp_path / 'nowhere.log'}: no such file",
        ),
        (
            [str(log), "--from", "3", "--to", "2"],
            ExitCode.CONFIG,
            "--from 3 --to 2: an empty window",
        ),
        ([str(log), "--to", "-1"], ExitCode.CONFIG, "--to: seconds after the first frame, >= 0"),
        (
            [str(log), "--from", "500"],
            ExitCode.FAILURE,
            "--from 500 s is past the log's end (3.99 s after its first frame)",
        ),
        ([str(garbage)], ExitCode.FAILURE, "no readable CAN frame, 40 damaged line(s) (first: "),
        ([str(empty)], ExitCode.FAILURE, f"{empty}: empty: no CAN frame in it"),
        (
            [str(log), "--set", "observer.bandwidth=-2"],
            ExitCode.CONFIG,
            "--set observer.bandwidth=-2: observer.bandwidth: Input should be greater than 0",
        ),
        (
            [str(log), "--set", "observr.bandwidth=2"],
            ExitCode.CONFIG,
            "config error: --set observr.bandwidth=2: observr: unknown key (allowed: ",
        ),
        ([str(log), "--to", "0"], ExitCode.CONFIG, "--to 0: an empty window"),
        # one log or many: an option out of range is never ignored (before: exit 0 with one log)
        ([str(log), "--jobs", "0"], ExitCode.CONFIG, "--jobs: must be at least 1, got 0"),
        (
            [str(log), "--to", "0.0001"],
            ExitCode.FAILURE,
            "the window --to 0.0001 s holds no command frame or no feedback sample of drive",
        ),
        # in a batch, a bad --set is one config error before any log replays
        (
            [str(results_root), "--set", "observr.bandwidth=2"],
            ExitCode.CONFIG,
            "config error: --set observr.bandwidth=2: observr: unknown key (allowed: ",
        ),
    ]
    for argv, code, message in cases:
        shutil.rmtree(out, ignore_errors=True)
        try:
            got = cli.main(["replay", *argv, "--out", out])
        except SystemExit as exit_:  # the CLI's config errors exit through main's handler
            got = exit_.code
        captured = capsys.readouterr()
        assert got == code, (argv, captured.err)
        assert len(captured.err.strip().splitlines()) == 1 and message in captured.err, (
            argv,
            captured.err,
        )
        if code == ExitCode.CONFIG:
            assert not Path(out).exists() and not captured.out, argv  # nothing replayed
    # in a batch, a missing file is one failed log; the others replay
    assert (
        cli.main(["replay", str(tmp_path / "nowhere" / "can.log"), str(log), "--out", out])
        == ExitCode.FAILURE
    )
    assert f"{tmp_path / 'nowhere' / 'can.log'}: no such file" in capsys.readouterr().err
