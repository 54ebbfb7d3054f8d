"""The fault matrix, processes: the emulator killed and restarted, SIGINT and SIGTERM of the
service, SIGKILL of the service. Every process is real and ended by its PID; buses are python-can
virtual channels in the service's process or python-can-remote on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from drivers.bus import open_bus
from sim.emulator import ControlCodec
from tests.conftest import REPO, demo_config, run_cli
from tests.emulator_helpers import stop_process, unique_channel, wait_until
from tests.faults.conftest import assert_motor_safe
from tests.test_remote import emulator_process, remote_server

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml
COMMAND_ID = 0x200  # PME1R_Command, + node id (drivers/pme1r.dbc)
CONTROL_ID = 0x060  # PME1R_Control, + node id
RUN_KEYS = {
    "schema",
    "run_id",
    "run_group",
    "drive",
    "protocol",
    "identity",
    "host",
    "config_sha256",
    "started_utc",
    "ended_utc",
    "reason",
    "fault",
    "stopped_by",
    "faults",
    "loop",
    "samples",
    "commands",
    "excitation",
    "observer",
    "confidence",
    "control",
    "control_unlogged",
    "emulator",
    "sinks",
    "warnings",
    "traceback",
    "versions",
}


def _start_service(config: Path, out: Path, duration: float, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as stream:  # the child keeps its own descriptor
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pieso_hil",
                "run",
                str(config),
                "--duration",
                str(duration),
                "--out",
                str(out),
            ],
            cwd=REPO,
            stdout=stream,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def _periodic_run(out: Path) -> dict[str, Any] | None:
    """The run.json the periodic writer left (atomic writes: never half a file), None before it."""
    files = sorted(out.glob("*/run.json"))
    return json.loads(files[-1].read_text()) if files else None


def _running_ticks(out: Path) -> int:
    document = _periodic_run(out)
    return int(document["loop"]["ticks"]) if document else 0


def _results(out: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    return yaml.safe_load((run_dir / "identified.yaml").read_text()), json.loads(
        (run_dir / "run.json").read_text()
    )


def _remote_config(tmp_path: Path, address: str, name: str = "run.yaml") -> Path:
    """The demo config on the python-can-remote bus at ``address``, no in-process emulator."""
    folder = (
        tmp_path / f"service-{Path(name).stem}"
    )  # demo_config's emulator.yaml must not replace pieso-sim's
    folder.mkdir()
    path = demo_config(
        folder, unique_channel("proc"), results={"periodic_s": 0.5}, sinks={"status_line": "off"}
    )
    document = yaml.safe_load(path.read_text())
    del document["emulator"]
    document["bus"] = {"interface": "remote", "channel": address}
    path.write_text(yaml.safe_dump(document))
    return path


def _stopped_stats(emulator: subprocess.Popen[str]) -> dict[str, Any]:
    """SIGTERM pieso-sim and read the stats of its last JSON line."""
    assert stop_process(emulator) == 0
    line = emulator.stdout.read().strip().splitlines()[-1]  # type: ignore[union-attr]
    stopped = json.loads(line)
    assert stopped["event"] == "stopped"
    return stopped


def _host_frames(can_log: Path) -> list[tuple[str, float | int]]:
    """The service's own frames in its can.log, in order: ("command", volts) and ("control", request)."""
    frames: list[tuple[str, float | int]] = []
    for message in can.LogReader(str(can_log)):
        if message.is_rx:
            continue
        if message.arbitration_id == COMMAND_ID + 1:
            frames.append(("command", struct.unpack("<f", bytes(message.data[:4]))[0]))
        elif message.arbitration_id == CONTROL_ID + 1:
            frames.append(("control", message.data[0]))
    return frames


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_sigint_and_sigterm_mid_run_stop_the_motor_and_write_results(
    tmp_path: Path, sig: signal.Signals, code: int
) -> None:
    """Row "SIGINT, SIGTERM": zero command, drive disabled, results written, exit 130 / 143."""
    config = demo_config(
        tmp_path, unique_channel("sig"), results={"periodic_s": 0.5}, sinks={"status_line": "off"}
    )
    out = tmp_path / "runs"
    process = _start_service(config, out, 60, tmp_path / "run.log")
    try:
        wait_until(
            lambda: _running_ticks(out) >= 150 or process.poll() is not None,
            30.0,
            poll=0.05,
            what="the run's periodic results",
        )
        assert process.poll() is None, (tmp_path / "run.log").read_text()
        process.send_signal(sig)
        process.wait(30)
    finally:
        stop_process(process)
    log = (tmp_path / "run.log").read_text()
    assert process.returncode == code, log
    assert "Traceback" not in log
    identified, run = _results(out)
    assert run["reason"] == sig.name and run["fault"] is None and 150 <= run["loop"]["ticks"] < 6000
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    assert (
        identified["parameters"]["b"]["value"] != 0.0 and "validation" in identified
    )  # the final write, not a periodic one
    print(
        f"{sig.name}: exit {process.returncode} after {run['loop']['ticks']} ticks; emulator {run['emulator']['commands_received']} commands, last {run['emulator']['last_command']}"
    )


@pytest.mark.timeout(90)
def test_a_stalled_service_process_goes_on_when_fresh_feedback_follows(tmp_path: Path) -> None:
    """Row "the host stalls": SIGSTOP the service (its emulator inside, as in the demo) for 300 ms,
    three times: the loop skips and counts the missed deadlines, and the run goes on, because on
    waking the drive's feedback comes again. A 300 ms stall is 30 ticks, wider than the 20-tick
    watchdog: only ticks the loop ran, over the time they span, count as ticks without feedback
    (the drive's own 0.5 s watchdog covers the motor while the host is stopped)."""
    config = demo_config(
        tmp_path, unique_channel("stall"), results={"periodic_s": 0.2}, sinks={"status_line": "off"}
    )
    out = tmp_path / "runs"
    process = _start_service(config, out, 6, tmp_path / "run.log")
    try:
        for ticks in (100, 200, 300):
            wait_until(
                lambda: _running_ticks(out) >= ticks or process.poll() is not None,
                30.0,
                poll=0.02,
                what=f"tick {ticks}",
            )
            assert process.poll() is None, (tmp_path / "run.log").read_text()
            process.send_signal(signal.SIGSTOP)
            time.sleep(0.3)  # the stall under test, not a synchronisation
            process.send_signal(signal.SIGCONT)
        process.wait(60)
    finally:
        stop_process(process)
    log = (tmp_path / "run.log").read_text()
    assert process.returncode == 0, log
    _, run = _results(out)
    assert run["reason"] == "completed" and run["fault"] is None, run["fault"]
    assert run["loop"]["missed_deadlines"] >= 3 * 20, run[
        "loop"
    ]  # three stalls of ~30 periods, skipped past 5
    assert run["loop"]["ticks"] == 600 and run["emulator"]["watchdog_trips"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    print(
        f"3 stalls of 300 ms: {run['loop']['missed_deadlines']} deadlines skipped, {run['loop']['ticks_run']} ticks run, "
        f"{run['samples']}"
    )


@pytest.mark.timeout(120)
def test_emulator_killed_stops_the_run_and_a_new_run_reconnects(tmp_path: Path) -> None:
    """Row "emulator process killed, then restarted": the run stops with a fault (zero command and
    disable on the wire, results written); a new pieso-sim on the same python-can-remote server and
    a new ``pieso-hil run`` then complete, the server never restarted."""
    with remote_server(tmp_path) as address:
        first_dir = tmp_path / "first"
        first_dir.mkdir()
        out = tmp_path / "runs"
        with emulator_process(first_dir, address, timing={"watchdog_timeout": 0.5}) as emulator:
            assert json.loads(emulator.stdout.readline())["event"] == "started"
            service = _start_service(
                _remote_config(tmp_path, address), out, 60, tmp_path / "run.log"
            )
            try:
                wait_until(
                    lambda: _running_ticks(out) >= 100 or service.poll() is not None,
                    30.0,
                    poll=0.05,
                    what="the run against pieso-sim",
                )
                assert service.poll() is None, (tmp_path / "run.log").read_text()
                os.kill(emulator.pid, signal.SIGKILL)
                emulator.wait(10)
                killed_at = time.monotonic()
                service.wait(30)
                stopped_after = time.monotonic() - killed_at
            finally:
                stop_process(service)
        log = (tmp_path / "run.log").read_text()
        assert service.returncode == 1, log
        assert "pieso-hil: fault: stale_feedback" in log and "Traceback" not in log
        identified, run = _results(out)
        assert (
            run["reason"] == "fault"
            and run["fault"]["code"] == "stale_feedback"
            and "validation" in identified
        )
        assert run["fault"]["ticks_since_new_sample"] <= 20  # demo_config(tolerant=True): 20 ticks
        # the killed drive cannot be asked: the service's own record of the wire stands in for it
        (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
        frames = _host_frames(run_dir / "can.log")
        commands = [value for kind, value in frames if kind == "command"]
        assert commands and max(abs(v) for v in commands) <= MAX_COMMAND
        last_command = max(i for i, (kind, _) in enumerate(frames) if kind == "command")
        assert (
            frames[last_command] == ("command", 0.0) and ("control", 0) in frames[last_command:]
        )  # zero, then DISABLE

        # a new emulator on the same server, and a new run: nothing else restarted
        second_dir = tmp_path / "second"
        second_dir.mkdir()
        out2 = tmp_path / "runs2"
        with emulator_process(second_dir, address, timing={"watchdog_timeout": 0.5}) as emulator:
            assert json.loads(emulator.stdout.readline())["event"] == "started"
            done = run_cli(
                "run",
                str(_remote_config(tmp_path, address, "run2.yaml")),
                "--duration",
                "3",
                "--out",
                str(out2),
                timeout=60,
            )
            assert done.returncode == 0, done.stderr
            stats = _stopped_stats(emulator)
        _, run2 = _results(out2)
    assert run2["reason"] == "completed" and run2["loop"]["ticks"] == 300
    assert_motor_safe(stats, MAX_COMMAND)
    assert stats["watchdog_trips"] == 0
    print(
        f"killed after {run['loop']['ticks']} ticks: fault {run['fault']['code']} at tick {run['loop']['ticks']}, "
        f"service ended {stopped_after:.2f} s after the kill, exit {service.returncode}; second run {run2['loop']['ticks']} ticks, "
        f"{stats['commands_received']} commands, exit {done.returncode}"
    )


@pytest.mark.timeout(90)
def test_sigkill_of_the_service_the_drives_watchdog_zeroes_the_motor(tmp_path: Path) -> None:
    """Row "SIGKILL of the service": pieso-sim (its own process) trips its watchdog, zeroes and
    disables the motor; the run folder's periodic identified.yaml and run.json parse, complete.

    The last command the drive saw is the service's last excitation, not zero (nothing ran after
    the kill): the check is the watchdog's trip and a zero applied input instead.
    """
    watchdog_s = 0.5
    with (
        remote_server(tmp_path) as address,
        emulator_process(tmp_path, address, timing={"watchdog_timeout": watchdog_s}) as emulator,
    ):
        assert json.loads(emulator.stdout.readline())["event"] == "started"
        out = tmp_path / "runs"
        status_bus = open_bus({"interface": "remote", "channel": address})
        codec = ControlCodec()
        try:
            service = _start_service(
                _remote_config(tmp_path, address), out, 60, tmp_path / "run.log"
            )
            try:
                wait_until(
                    lambda: _running_ticks(out) >= 150 or service.poll() is not None,
                    30.0,
                    poll=0.05,
                    what="the run against pieso-sim",
                )
                assert service.poll() is None, (tmp_path / "run.log").read_text()
                os.kill(service.pid, signal.SIGKILL)
                killed_at = time.monotonic()
                assert service.wait(10) == -signal.SIGKILL
            finally:
                stop_process(service)

            def tripped() -> bool:  # the emulator's SimStatus frame, every heartbeat (100 ms)
                frame = status_bus.recv(0.2)
                return bool(
                    frame is not None
                    and codec.name_of(frame) == "SimStatus"
                    and codec.decode(frame)[1]["WatchdogTrips"] >= 1
                )

            wait_until(tripped, 10.0, poll=0.0, what="the emulator's watchdog to trip")
            seen_at = time.monotonic()
        finally:
            status_bus.shutdown()
        stats = _stopped_stats(emulator)
    assert (
        stats["watchdog_trips"] == 1 and stats["applied_input"] == 0.0 and stats["enabled"] is False
    )
    assert stats["commands_flagged"] == 0 and stats["max_abs_command"] <= MAX_COMMAND + 1e-6
    # emulator times are time.monotonic() of its own process: the same clock as ours
    trip_after_last = stats["watchdog_tripped_at"] - stats["last_command_at"]
    assert trip_after_last == pytest.approx(watchdog_s, abs=0.05)
    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    run = json.loads((run_dir / "run.json").read_text())
    identified = yaml.safe_load((run_dir / "identified.yaml").read_text())
    assert (
        set(run) == RUN_KEYS
        and run["reason"] == "running"
        and run["fault"] is None
        and run["loop"]["ticks"] >= 150
    )
    assert identified["parameter_names"] == ["b", "d", "q"]
    assert all(
        isinstance(identified["parameters"][name]["value"], float)
        for name in identified["parameter_names"]
    )
    assert not list(run_dir.glob(".*.tmp"))  # no temporary file left half-written
    print(
        f"SIGKILL after {run['loop']['ticks']} ticks (periodic run.json); drive's last command {stats['last_command']:.4g} V; "
        f"watchdog tripped {stats['watchdog_tripped_at'] - killed_at:.3f} s after the kill, {trip_after_last:.3f} s after the last command "
        f"(seen on the bus {seen_at - killed_at:.2f} s after)"
    )
