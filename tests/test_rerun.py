"""The Rerun sink: modes from the command line, and real .rrd files read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import threading
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import yaml

from pieso_hil.sinks.rerun.config import DEFAULT_CONNECT_URL, RerunSinkConfig

from .conftest import CONFIGS, long_run, run_cli

rr = pytest.importorskip(
    "rerun", reason="rerun-sdk is not installed (pip install 'rerun-sdk>=0.41')"
)
from rerun.chunk import RrdReader  # noqa: E402

from pieso_hil.core.pipeline import (
    Snapshot,  # noqa: E402
    TickRecord,  # noqa: E402
)
from pieso_hil.runtime.clock import LoopStats  # noqa: E402
from pieso_hil.sinks.rerun.layout import layout_for  # noqa: E402
from pieso_hil.sinks.rerun.sink import RerunSink  # noqa: E402


def write_config(
    directory: Path, channel: str, rerun: dict[str, Any] | None = None, slow_machine: bool = False
) -> Path:
    """The demo config with its own bus channel and ``sinks.rerun``, written into ``directory``.

    The watchdogs are tolerant as in ``tests.conftest.demo_config`` (20 ticks, the emulated drive's
    0.5 s); ``slow_machine`` widens them further: a software-rendered browser can hold both cores of
    this machine for tens of ms.
    """
    config = yaml.safe_load((CONFIGS / "pme1r_demo.yaml").read_text())
    config["bus"]["channel"] = channel
    emulator_config = yaml.safe_load((CONFIGS / "emulator" / "pme1r.yaml").read_text())
    config["safety"]["feedback_timeout_ticks"] = 200 if slow_machine else 20
    emulator_config["timing"]["watchdog_timeout"] = 2.0 if slow_machine else 0.5
    emulator = directory / "emulator.yaml"
    emulator.write_text(yaml.safe_dump(emulator_config))
    config["emulator"]["config"] = str(emulator)
    config["sinks"] = {"status_line": "off", **({"rerun": rerun} if rerun is not None else {})}
    path = directory / "run.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def read_recording(path: Path) -> tuple[dict[str, dict[str, list[Any]]], Any]:
    """Per entity path, the temporal columns (tick, values) in tick order; and the reader."""
    reader = RrdReader(path)
    columns: dict[str, dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        table = chunk.to_record_batch().to_pydict()
        entity = chunk.entity_path.lstrip("/")
        for name, values in table.items():
            if name in ("tick", "time", "Scalars:scalars", "StateChange:state"):
                columns[entity][name].extend(values)
    ordered: dict[str, dict[str, list[Any]]] = {}
    for entity, table in columns.items():
        order = np.argsort(table["tick"], kind="stable")
        ordered[entity] = {name: [values[i] for i in order] for name, values in table.items()}
    return ordered, reader


def blueprint_queries(reader: Any) -> set[str]:
    """Every entity path the file's blueprint views include (their ViewContents queries)."""
    paths: set[str] = set()
    (store,) = reader.blueprints()
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if "ViewContents:query" in name:
                for rows in batch.column(name).to_pylist():
                    for query in rows or []:
                        paths.add(query.removeprefix("+ ").lstrip("/"))
    return paths


# -- modes ------------------------------------------------------------------------------------


def test_modes_from_the_command_line_replace_the_configs_and_keep_its_other_fields() -> None:
    base = RerunSinkConfig(save=True, grpc_port=4321, live_window_s=12)
    config = RerunSinkConfig.from_cli(["serve", "save", "connect"], base)
    assert config.modes == ["save", "serve", f"connect={DEFAULT_CONNECT_URL}"]
    assert (config.grpc_port, config.live_window_s, config.live) == (4321, 12, True)
    assert RerunSinkConfig.from_cli(["connect=rerun+http://127.0.0.1:1234/proxy"], None).modes == [
        "connect=rerun+http://127.0.0.1:1234/proxy"
    ]
    assert RerunSinkConfig.from_cli(["spawn"], None).save is False


@pytest.mark.parametrize(
    "values, message",
    [
        (["bogus"], "unknown mode 'bogus' (allowed: save, serve, connect=URL, spawn)"),
        (["save=yes"], "unknown mode 'save=yes'"),
        (["connect=http://127.0.0.1:9876"], "is not a Rerun gRPC URL"),
        ([], "no mode enabled"),
    ],
)
def test_a_bad_mode_is_one_clear_error(values: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")) as error:
        RerunSinkConfig.from_cli(values, None)
    assert "\n" not in str(error.value)


def test_the_cli_reports_a_bad_mode_in_one_line(tmp_path: Path) -> None:
    config = write_config(tmp_path, "rr-test-badmode")
    result = run_cli(
        "run", str(config), "--rerun", "sideways", "--out", str(tmp_path / "runs"), timeout=60
    )
    assert result.returncode == 3, result.stderr
    assert (
        result.stderr.strip()
        == "pieso-hil: config error: --rerun: unknown mode 'sideways' (allowed: save, serve, connect=URL, spawn)"
    )


def test_spawn_without_a_display_is_one_line_before_the_drive_is_touched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No DISPLAY: ``--rerun spawn`` (or ``sinks.rerun.spawn``) is a config error naming the ways
    that work, exit 3, no run folder (before 2026-12-25 the run began and faulted at 0 ticks)."""
    config = write_config(tmp_path, "rr-test-spawn")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = run_cli(
        "run", str(config), "--rerun", "spawn", "--out", str(tmp_path / "runs"), timeout=60
    )
    assert result.returncode == 3, result.stderr
    assert result.stderr.strip() == (
        "pieso-hil: config error: --rerun: spawn: no display here (DISPLAY/WAYLAND_DISPLAY unset);"
        " use serve and open its URL, or save and `pieso-hil view` the run.rrd"
    )
    assert not (tmp_path / "runs").exists()


def test_view_says_when_the_recording_is_missing(tmp_path: Path) -> None:
    result = run_cli("view", str(tmp_path), timeout=60)
    assert result.returncode == 1
    assert (
        result.stderr.strip()
        == f"pieso-hil: view: {tmp_path} has no run.rrd, nor <drive>/run.rrd of several drives (record a run with `pieso-hil run CONFIG --rerun save`)"
    )
    result = run_cli("view", str(tmp_path / "nothing.rrd"), timeout=60)
    assert (result.returncode, result.stderr.strip()) == (
        1,
        f"pieso-hil: view: {tmp_path / 'nothing.rrd'}: no such run folder or .rrd file",
    )
    config = tmp_path / "config.yaml"
    config.write_text("drive: {}\n")  # a file, but no recording: never handed to the viewer
    result = run_cli("view", str(config), timeout=60)
    assert (result.returncode, result.stderr.strip()) == (
        1,
        f"pieso-hil: view: {config}: not a recording: give a run folder, a .rrd file or a .rbl"
        " blueprint",
    )


def test_view_names_a_bind_or_port_it_cannot_listen_on_before_starting_the_viewer(
    tmp_path: Path,
) -> None:
    """Before: an unknown --bind was a traceback; a --port another program held was taken for
    the viewer's (the readiness check connected to it) and the error named the gRPC port; a
    port out of range reached the viewer, whose own reason was not shown."""
    import socket

    recording = tmp_path / "run.rrd"
    stream = rr.RecordingStream("pieso-hil-view-test")
    stream.save(str(recording))
    stream.log("x", rr.Scalars(1.0))
    stream.flush()
    stream.disconnect()
    result = run_cli("view", str(recording), "--web", "--bind", "bogus.invalid", timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.startswith("pieso-hil: view: --bind 'bogus.invalid': not an address")
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        result = run_cli("view", str(recording), "--web", "--port", str(port), timeout=60)
    assert (result.returncode, result.stderr.strip()) == (
        2,
        f"pieso-hil: view: --port {port}: 127.0.0.1:{port} cannot be listened on"
        " (Address already in use)",
    )
    result = run_cli("view", str(recording), "--port", "99999", timeout=60)
    assert result.returncode == 2
    assert "argument --port: a port 0..65535 (0: a free one), got 99999" in result.stderr


# -- a real run, read back --------------------------------------------------------------------


def _recorded_run(folder: Path) -> tuple[subprocess.CompletedProcess[str], Path]:
    """A 6 s demo run with ``--rerun save``: the process and its results root. The watchdogs
    are the slow machine's: the run goes on beside the rest of the suite (the long-run lane)."""
    config = write_config(folder, "rr-test-save", slow_machine=True)
    runs = folder / "runs"
    return run_cli(
        "run", str(config), "--duration", "6", "--out", str(runs), "--rerun", "save", timeout=120
    ), runs


@long_run(_recorded_run)
def test_the_recording_of_an_emulator_run_matches_its_results(
    long_run_result: tuple[subprocess.CompletedProcess[str], Path], tmp_path: Path
) -> None:
    result, runs = long_run_result
    assert result.returncode == 0, result.stderr
    (run_dir,) = runs.iterdir()
    run = json.loads((run_dir / "run.json").read_text())
    identified = yaml.safe_load((run_dir / "identified.yaml").read_text())
    sink = run["sinks"]["rerun"]
    ticks = run["loop"]["ticks_run"]
    assert ticks > 0 and sink["offered"] == ticks and sink["errors"] == 0
    logged = ticks - sink["dropped"]
    assert sink["rows_per_entity"] == logged

    columns, reader = read_recording(run_dir / "run.rrd")
    (recording,) = reader.recordings()
    assert (recording.application_id, recording.recording_id) == ("pieso-hil", run_dir.name)

    names = identified["parameter_names"]
    layout = layout_for(
        "pme1r-demo", names, [identified["parameters"][n]["unit"] for n in names], "V", 2, True
    )
    expected = set(layout.entity_paths())
    assert blueprint_queries(reader) == expected, (
        "the blueprint is in the file and shows every entity"
    )
    assert expected <= set(columns), f"missing in the recording: {sorted(expected - set(columns))}"

    root = "drive/pme1r-demo"
    for series in layout.scalar_series():
        assert len(columns[series.path]["Scalars:scalars"]) == logged, series.path
        assert np.all(np.diff(columns[series.path]["tick"]) > 0), f"{series.path}: one row per tick"
    verdicts = columns[f"{root}/verdict"]["StateChange:state"]
    assert len(verdicts) == sink["verdict_rows"] >= 1
    assert verdicts[-1] == [identified["convergence"]["verdict"]]

    for name in names:
        theta = columns[f"{root}/theta/{name}"]["Scalars:scalars"]
        true = columns[f"{root}/theta_true/{name}"]["Scalars:scalars"]
        assert theta[-1] == [identified["parameters"][name]["value"]]
        assert {v[0] for v in true} == {identified["parameters"][name]["emulator_true"]}
    # run.json has the command as the drive's frame carries it (float32)
    assert np.float32(columns[f"{root}/command"]["Scalars:scalars"][-1][0]) == np.float32(
        run["commands"]["last_decided"]
    )
    position = columns[f"{root}/position"]["Scalars:scalars"]
    assert all(len(row) == 2 for row in position), "measured and estimated position"

    loop = run["loop"]
    lateness = np.array(columns["loop/lateness"]["Scalars:scalars"]).ravel()
    compute = np.array(columns["loop/compute"]["Scalars:scalars"]).ravel()
    if sink["dropped"] == 0:  # every tick is in the file: its figures are run.json's
        assert lateness.max() == pytest.approx(loop["lateness_max_us"], rel=1e-12)
        assert compute.max() == pytest.approx(loop["compute_max_us"], rel=1e-12)
        assert np.percentile(compute, 50) == pytest.approx(loop["compute_p50_us"], rel=1e-9)
        assert np.percentile(lateness, 99) == pytest.approx(loop["lateness_p99_us"], rel=1e-9)
        assert columns["loop/compute"]["tick"] == columns["loop/lateness"]["tick"]

    # its replay draws the same dashboard: the same entities (no emulator, so no true values),
    # one row per processed sample, the replay's final estimates; the run folder names its log
    # (before 2026-12-25 a folder was refused a dashboard, however many logs it held)
    replayed = run_cli(
        "replay",
        str(run_dir),
        "--out",
        str(tmp_path / "replays"),
        "--rerun",
        "save",
        timeout=300,
    )
    assert replayed.returncode == 0, replayed.stderr
    (replay_dir,) = (tmp_path / "replays").iterdir()
    replay_run = json.loads((replay_dir / "run.json").read_text())
    replay_sink, processed = replay_run["sinks"]["rerun"], replay_run["samples"]["processed"]
    assert (replay_sink["errors"], replay_sink["dropped"], replay_sink["rows_per_entity"]) == (
        0,
        0,
        processed,
    )
    replay_columns, replay_reader = read_recording(replay_dir / "run.rrd")
    replay_layout = layout_for(
        "pme1r-demo", names, [identified["parameters"][n]["unit"] for n in names], "V", 2, False
    )
    assert blueprint_queries(replay_reader) == set(replay_layout.entity_paths())
    for series in replay_layout.scalar_series():
        assert len(replay_columns[series.path]["Scalars:scalars"]) == processed, series.path
    replay_identified = yaml.safe_load((replay_dir / "identified.yaml").read_text())
    for name in names:
        assert replay_columns[f"{root}/theta/{name}"]["Scalars:scalars"][-1] == [
            replay_identified["parameters"][name]["value"]
        ]
    # each sample's command is the one decided from it, as the live run's tick shows it (before
    # 2026-12-25 the one held before it: a sample behind); the last sample's is the stop's zero,
    # the last command the log has
    decided: dict[str, float] = {}  # drive time -> the command decided at the tick it was newest
    with (run_dir / "trajectory.csv").open() as rows:
        for row in csv.DictReader(rows):  # a tick without a new sample repeats its drive time
            decided.setdefault(row["t"], float(row["command"]))
    with (replay_dir / "trajectory.csv").open() as rows:
        replayed_times = [row["t"] for row in csv.DictReader(rows)]  # each processed sample's
    replayed_commands = [v[0] for v in replay_columns[f"{root}/command"]["Scalars:scalars"]]
    assert len(replayed_commands) == len(replayed_times) == processed
    pairs = [
        (command, decided[t])
        for t, command in zip(replayed_times[:-1], replayed_commands[:-1])
        if t in decided  # two samples in one late tick: the command answered the newer
    ]
    assert len(pairs) >= processed // 6  # however late the ticks came (a 6 s run: 600 samples)
    assert [c for c, _ in pairs] == pytest.approx([d for _, d in pairs], abs=1e-9)

    # the replay's time axis is the drive's: samples lost from the log leave their stretch on it
    # (before 2026-12-25 it was the sample's index x the loop period, the lost stretch closed up)
    cut = tmp_path / "cut"
    cut.mkdir()
    shutil.copy(run_dir / "config.yaml", cut / "config.yaml")
    lines = (run_dir / "can.log").read_text().splitlines(keepends=True)
    feedback = [i for i, line in enumerate(lines) if " 181#" in line]  # the drive's samples
    lost = set(feedback[300:303])  # three samples in a row, mid-run
    (cut / "can.log").write_text("".join(line for i, line in enumerate(lines) if i not in lost))
    replayed = run_cli(
        "replay", str(cut), "--out", str(tmp_path / "cut-replay"), "--rerun", "save", timeout=300
    )
    assert replayed.returncode == 0, replayed.stderr
    (cut_dir,) = (tmp_path / "cut-replay").iterdir()
    assert json.loads((cut_dir / "run.json").read_text())["samples"]["lost_samples"] == 3
    with (cut_dir / "trajectory.csv").open() as rows:
        sample_times = np.array([float(row["t"]) for row in csv.DictReader(rows)])
    cut_columns, _ = read_recording(cut_dir / "run.rrd")
    shown = np.array(cut_columns[f"{root}/velocity"]["time"], dtype="timedelta64[ns]")
    assert shown.astype(np.int64) / 1e9 == pytest.approx(sample_times - sample_times[0], abs=1e-6)
    assert np.max(np.diff(sample_times)) == pytest.approx(0.04, abs=1e-6)


# -- drops ------------------------------------------------------------------------------------


def _fake_service(run_dir: Path, rate_hz: float = 100.0) -> SimpleNamespace:
    config = SimpleNamespace(
        drive=SimpleNamespace(name="fake"),
        input_unit="V",
        parameter_units=["rad/s^2/V", "1/s", "rad/s^2"],
        loop=SimpleNamespace(rate_hz=rate_hz),
    )
    settings = SimpleNamespace(parameter_names=("b", "d", "q"), order=2)
    return SimpleNamespace(
        config=config,
        pipeline=SimpleNamespace(
            identification=SimpleNamespace(observer=SimpleNamespace(settings=settings))
        ),
        true_parameters=None,
        recording_id=None,
        clock=SimpleNamespace(stats=LoopStats(period_s=1.0 / rate_hz)),
        run_dir=run_dir,
    )


def _snapshot(k: int) -> Snapshot:
    return Snapshot(
        t=k * 0.01,
        position=0.1 * k,
        velocity=-0.2 * k,
        x_hat=(0.1 * k + 1, 7.0),
        total_disturbance=0.5,
        theta_hat=(k, -k, 2.0 * k),
        command=0.25,
        pe_rate=1.0,
        verdict="settling" if k >= 20 else "warming up",
        adapting=True,
    )


def test_a_worker_that_falls_behind_drops_the_oldest_and_counts_it(tmp_path: Path) -> None:
    service = _fake_service(tmp_path)
    sink = RerunSink(RerunSinkConfig(save=True, queue_capacity=8, file_batch_s=0.01), service)
    sink.open()
    entered, release = threading.Event(), threading.Event()
    send = sink._columns

    def blocked_send(*args: Any) -> Any:  # holds the worker inside its first batch
        entered.set()
        release.wait(30)
        return send(*args)

    sink._columns = blocked_send  # type: ignore[method-assign]
    stats = service.clock.stats

    def tick(k: int) -> None:  # what the loop does: offer, then account the tick
        sink.offer(TickRecord(k, k * 0.01, 1e-5 * k, _snapshot(k)))
        stats.record(1e-5 * k, 1e-4 + 1e-6 * k)  # as DeadlineClock.done: the row, then the count
        stats.ticks += 1
        stats.ticks_run += 1

    tick(0)
    assert entered.wait(30), "the worker took the first tick"
    for k in range(1, 61):
        tick(k)
    release.set()
    sink.close()
    result = sink.stats()
    assert (result["offered"], result["dropped"], result["errors"]) == (61, 60 - 8, 0)
    assert result["rows_per_entity"] == 61 - result["dropped"]

    columns, _ = read_recording(tmp_path / "run.rrd")
    kept = [0, *range(61 - 8, 61)]  # the first (in the worker) and the newest 8
    assert columns["drive/fake/position"]["tick"] == kept
    assert columns["drive/fake/theta/d"]["Scalars:scalars"] == [[-float(k)] for k in kept]
    assert columns["drive/fake/position"]["Scalars:scalars"][-1] == [6.0, 7.0]
    # each tick's compute time arrives with the next tick; the last one at close
    compute = dict(
        zip(
            columns["loop/compute"]["tick"],
            np.array(columns["loop/compute"]["Scalars:scalars"]).ravel(),
        )
    )
    assert sorted(compute) == sorted({k - 1 for k in kept if k > 0} | {60})
    assert all(compute[k] == pytest.approx((1e-4 + 1e-6 * k) * 1e6, rel=1e-12) for k in compute)
    assert columns["drive/fake/verdict"]["StateChange:state"] == [["warming up"], ["settling"]]


# -- a stop never waits on a viewer -----------------------------------------------------------


def _ticks_run(run_dir_root: Path) -> int:
    """The loop's ticks in the run.json the service rewrites every second (0 before the first)."""
    try:
        (run_dir,) = run_dir_root.iterdir()
        return int(json.loads((run_dir / "run.json").read_text())["loop"]["ticks_run"])
    except (ValueError, OSError, KeyError):  # not there yet, or caught between two writes
        return 0


@pytest.mark.parametrize("viewer", ["stalled", "killed", "never connected"])
def test_a_stop_never_waits_on_a_viewer_and_the_file_is_complete(
    tmp_path: Path, viewer: str
) -> None:
    """SIGINT with a live viewer that is stopped (SIGSTOP), gone, or was never there: the run ends
    with its results, run.rrd holds every tick, and what the viewer missed is counted, not an error."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from pieso_hil.sinks.rerun.viewer import free_port, start_viewer, stop_viewer, wait_for_port

    from .conftest import REPO
    from .emulator_helpers import wait_until

    port = free_port()
    receiver = None
    if viewer != "never connected":  # a web viewer's gRPC server: what `connect` streams to
        receiver = start_viewer(
            [
                "--serve-web",
                "--bind",
                "127.0.0.1",
                "--port",
                str(port),
                "--web-viewer-port",
                str(free_port()),
            ]
        )
        wait_for_port("127.0.0.1", port, 60, receiver)
    config = write_config(
        tmp_path, f"rr-test-stop-{viewer.split()[0]}", {"stop_timeout_s": 0.5}, slow_machine=True
    )
    runs = tmp_path / "runs"
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    command = [
        sys.executable,
        "-m",
        "pieso_hil",
        "run",
        str(config),
        "--duration",
        "300",
        "--out",
        str(runs),
        "--rerun",
        "save",
        "--rerun",
        f"connect={url}",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "CI": "1"}
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env=env,
        start_new_session=True,
    )
    try:
        wait_until(lambda: _ticks_run(runs) >= 100, 120, 0.1, what="the loop's first second")
        if receiver is not None and viewer == "stalled":
            os.kill(receiver.pid, signal.SIGSTOP)
        elif receiver is not None:
            receiver.kill()
            receiver.wait(30)
        stalled_at = _ticks_run(runs)
        wait_until(
            lambda: _ticks_run(runs) >= stalled_at + 300, 120, 0.1, what="3 s more of the loop"
        )
        signalled = time.monotonic()
        os.killpg(process.pid, signal.SIGINT)
        code = process.wait(60)
        exited_s = time.monotonic() - signalled
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(30)
        if receiver is not None:
            if viewer == "stalled":
                os.kill(receiver.pid, signal.SIGCONT)
            stop_viewer(receiver)
    output = process.stdout.read().decode(errors="replace") if process.stdout else ""
    assert code == 130, output[-3000:]
    (run_dir,) = runs.iterdir()
    run = json.loads((run_dir / "run.json").read_text())
    assert run["commands"]["zero_sent_at_stop"] is True, "the motor was zeroed and disabled"
    sink = run["sinks"]["rerun"]
    assert (sink["errors"], sink["dropped"]) == (0, 0), sink
    live = sink["live"]
    print(
        f"{viewer}: exited {exited_s:.2f} s after SIGINT, the sink's stop {sink['stop_s']:.2f} s, live {live}"
    )
    # the sink claims no delivery it did not see: the final flush failed or the feed was abandoned
    # (a stopped viewer's socket buffers can take the last batches; its disconnect then blocks)
    assert live["flushed"] is False or live["abandoned"] is True, live
    assert live["rows_sent"] + live["rows_dropped"] == sink["live_rows"], live
    columns, _ = read_recording(run_dir / "run.rrd")
    ticks = run["loop"]["ticks_run"]
    assert sink["offered"] == ticks and len(columns["drive/pme1r-demo/position"]["tick"]) == ticks
    assert columns["loop/compute"]["tick"] == columns["loop/lateness"]["tick"], (
        "the last compute row is in the file"
    )
