"""The emulator as its own process, reached through python-can-remote on 127.0.0.1 (server and
emulator started and stopped by the test by PID)."""

from __future__ import annotations

import contextlib
import json
import math
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from drivers.base import Lifecycle
from drivers.bus import open_bus
from drivers.errors import CommandRefused
from drivers.pme1r import PME1RDrive
from sim.emulator import ControlCodec
from tests.emulator_helpers import free_port, stop_process, unique_channel, wait_until


def _port_open(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.2):
        return True
    return False


@contextlib.contextmanager
def remote_server(tmp_path: Path) -> Iterator[str]:
    """A python-can-remote server on 127.0.0.1 serving a virtual channel; yields the channel address."""
    port = free_port()
    log = open(tmp_path / "server.log", "wb")
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "--interface",
            "virtual",
            "--channel",
            unique_channel("remote"),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "-v",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_until(
            lambda: _port_open(port) or server.poll() is not None, 20.0, what="the remote server"
        )
        assert server.poll() is None, (tmp_path / "server.log").read_text()
        yield f"127.0.0.1:{port}"
    finally:
        stop_process(server)
        log.close()


@contextlib.contextmanager
def emulator_process(tmp_path: Path, address: str, **config: object) -> Iterator[subprocess.Popen]:
    path = tmp_path / "emulator.yaml"
    path.write_text(yaml.safe_dump({"bus": {"interface": "remote", "channel": address}, **config}))
    process = subprocess.Popen(
        [sys.executable, "-m", "sim", "--config", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield process
    finally:
        stop_process(process)


def test_driver_and_emulator_across_processes(tmp_path: Path) -> None:
    # the drive's watchdog tolerant (2 s): a stall of this shared machine must not read as a host
    # that stopped commanding
    with (
        remote_server(tmp_path) as address,
        emulator_process(
            tmp_path, address, node_id=2, timing={"watchdog_timeout": 2.0}
        ) as emulator,
    ):
        started = json.loads(emulator.stdout.readline())
        assert started["event"] == "started" and started["true_parameters"] == pytest.approx(
            [25.3, -1.54, -0.50]
        )
        b, d, q = started["true_parameters"]
        drive = PME1RDrive({"interface": "remote", "channel": address}, node_id=2)
        drive.configure()
        wait_until(lambda: drive.read().feedback, 20.0, what="feedback from the emulator process")
        t = time.monotonic()
        drive.activate()
        activation = time.monotonic() - t
        assert drive.state is Lifecycle.ACTIVE
        start = drive.read().feedback
        velocities: list[float] = []
        times: list[float] = []
        # 1.5 s of the drive's own sample clock, however late this host's ticks wake: a count of
        # wall-clock ticks would be the machine's speed, not the drive's
        next_tick = time.monotonic()
        give_up = next_tick + 60.0
        while not times or times[-1] - (times[0] if start is None else start.sample_time) < 1.5:
            assert time.monotonic() < give_up, f"only {len(times)} samples in 60 s"
            result = drive.read()
            if result.feedback is not None:
                velocities.append(result.feedback.velocity)
                times.append(result.feedback.sample_time)
            drive.command(3.0)
            next_tick += 0.01
            time.sleep(max(0.0, next_tick - time.monotonic()))  # the host's tick period
        t0 = times[0] if start is None else start.sample_time
        errors = [
            v - (b * 3.0 + q) / -d * (1 - math.exp(d * (s - t0)))
            for v, s in zip(velocities, times)
            if s - t0 > 0.3
        ]
        assert len(errors) > 20 and abs(statistics.median(errors)) < 0.05 * (b * 3.0 + q) / -d
        assert drive.deactivate() is True
        with pytest.raises(CommandRefused):
            drive.command(1.0)
        sent_commands = drive.frames_sent - 2  # minus ENABLE and DISABLE
        # The emulator's own counters come back in its SimStatus frame.
        control = ControlCodec()
        status_bus = open_bus({"interface": "remote", "channel": address})
        try:

            def counted() -> bool:
                frame = status_bus.recv(0.2)
                return bool(
                    frame is not None
                    and control.name_of(frame) == "SimStatus"
                    and control.decode(frame)[1]["CommandsReceived"] == sent_commands
                )

            wait_until(counted, 10.0, what="the emulator to count every command")
        finally:
            status_bus.shutdown()
        drive.close()
        assert stop_process(emulator) == 0
        stopped = json.loads(emulator.stdout.read().strip().splitlines()[-1])
        assert stopped["commands_received"] == sent_commands and stopped["commands_flagged"] == 0
        assert not stopped["enabled"] and stopped["watchdog_trips"] == 0
        print(f"activation round trip over python-can-remote: {activation * 1e3:.1f} ms")


def test_exit_knob_crashes_the_emulator_process(tmp_path: Path) -> None:
    with (
        remote_server(tmp_path) as address,
        emulator_process(tmp_path, address, node_id=1, faults={"exit_code": 7}) as emulator,
    ):
        assert json.loads(emulator.stdout.readline())["event"] == "started"
        bus = open_bus({"interface": "remote", "channel": address})
        try:
            bus.send(ControlCodec().control("exit", 0.0, target=1))
            assert emulator.wait(20.0) == 7
        finally:
            bus.shutdown()
