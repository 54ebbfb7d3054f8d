"""The fault matrix, sinks: a Zenoh peer killed, the Zenoh router killed under a service that is
its client, the Rerun viewer killed. The loop must run on unchanged, its drops counted. Every
process is real, on 127.0.0.1 (run under tools/isolated), ended by its PID."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path
from typing import Any

import pytest

from pieso_hil.sinks.rerun.viewer import (
    rerun_executable,
    start_viewer,
    stop_viewer,
    wait_for_port,
)
from tests.faults.conftest import assert_motor_safe
from tests.test_zenoh_e2e import (
    DRIVE,
    ZENOH_CONFIGS,
    _ask,
    _finished,
    _results,
    _running_ticks,
)
from tests.test_zenoh_helpers import (
    client_session,
    free_port,
    loopback_json5,
    run_config,
    start_cli,
    stop_process,
    wait_until,
)

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml


def _assert_every_tick_accounted(run: dict[str, Any], sink: dict[str, Any], ticks: int) -> None:
    """The clock kept its deadlines and every tick run reached the sink's hand-off: handled or dropped, counted."""
    assert run["reason"] == "completed" and run["fault"] is None and run["loop"]["ticks"] == ticks
    offered = run["loop"]["ticks_run"]
    assert sink["offered"] == offered and sink["handled"] + sink["dropped"] == offered


@pytest.mark.timeout(90)
def test_a_stuck_then_killed_zenoh_peer_never_stalls_the_loop(tmp_path: Path) -> None:
    """Row "Zenoh peer killed": a watcher (a peer) stops reading (SIGSTOP), then is killed (SIGKILL)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh = {"config": str(loopback_json5(tmp_path / "z.json5", port)), "wait_for_subscriber_s": 20}
    watcher = start_cli(
        "watch", "--connect", endpoint, "--timeout", "60", log=tmp_path / "watch.log"
    )
    service = start_cli(
        "run", str(run_config(tmp_path, zenoh)), "--duration", "6", log=tmp_path / "run.log"
    )
    try:
        wait_until(
            lambda: _running_ticks(tmp_path) > 100, 30.0, what="the loop to run with the watcher"
        )
        os.kill(
            watcher.pid, signal.SIGSTOP
        )  # a subscriber that no longer reads: its socket fills up
        stopped_at = _running_ticks(tmp_path)
        with client_session(port) as session:  # control is off: stop is refused, the run goes on
            refused = _ask(session, f"pieso/{DRIVE}/control/stop")
        assert refused["accepted"] is False and "disabled" in refused["reason"]
        wait_until(
            lambda: _running_ticks(tmp_path) > stopped_at + 150,
            30.0,
            what="the loop to go on past the stuck watcher",
        )
        os.kill(watcher.pid, signal.SIGKILL)  # and then it is gone without a goodbye
        watcher.wait(10)
        assert _finished(service, tmp_path / "run.log", 30) == 0, (tmp_path / "run.log").read_text()
    finally:
        stop_process(watcher)
        stop_process(service)
    _, run = _results(tmp_path)
    sink = run["sinks"]["zenoh"]
    _assert_every_tick_accounted(run, sink, 600)
    assert run["control"] == [] and sink["errors"] == 0
    assert sink["unmatched"]["state"] > 0  # published after the watcher died: lost, and counted
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    print(
        f"peer stopped at tick {stopped_at}, killed later; ticks {run['loop']['ticks']}, offered {sink['offered']}, dropped {sink['dropped']}, "
        f"unmatched {sink['unmatched']['state']}, put failures {sink['put_failures']}, put max {sink['put_max_us']} us"
    )


@pytest.mark.timeout(90)
def test_the_zenoh_router_killed_under_its_client_service(tmp_path: Path) -> None:
    """Row "Zenoh router killed": the service is a client of the router (README, "a router");
    SIGKILL of the router mid-run leaves the loop running to its end; what went nowhere is counted."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_cli("router", "--listen", endpoint, log=tmp_path / "router.log")
    service = None
    try:
        wait_until(
            lambda: (
                "listening on" in (tmp_path / "router.log").read_text() or router.poll() is not None
            ),
            20.0,
            what="the router",
        )
        assert router.poll() is None, (tmp_path / "router.log").read_text()
        zenoh = {
            "config": str(ZENOH_CONFIGS / "client.json5"),
            "connect": [endpoint],
            "wait_for_subscriber_s": 20,
        }
        with client_session(port, mode="client") as session:
            states: list[int] = []
            session.declare_subscriber(
                f"pieso/{DRIVE}/state",
                lambda sample: states.append(json.loads(sample.payload.to_bytes())["tick"]),
            )
            service = start_cli(
                "run", str(run_config(tmp_path, zenoh)), "--duration", "6", log=tmp_path / "run.log"
            )
            wait_until(
                lambda: len(states) > 100 or service.poll() is not None,
                30.0,
                what="state through the router",
            )
            assert service.poll() is None, (tmp_path / "run.log").read_text()
            os.kill(router.pid, signal.SIGKILL)
            router.wait(10)
            received_before = len(states)
            wait_until(
                lambda: (
                    _running_ticks(tmp_path) > received_before + 150 or service.poll() is not None
                ),
                30.0,
                what="the loop to go on without the router",
            )
            assert _finished(service, tmp_path / "run.log", 30) == 0, (
                tmp_path / "run.log"
            ).read_text()
    finally:
        if service is not None:
            stop_process(service)
        stop_process(router)
    log = (tmp_path / "run.log").read_text()
    assert "Traceback" not in log
    _, run = _results(tmp_path)
    sink = run["sinks"]["zenoh"]
    _assert_every_tick_accounted(run, sink, 600)
    assert sink["errors"] == 0
    assert sink["unmatched"]["state"] > 0  # published after the router died: lost, and counted
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    print(
        f"router killed after {received_before} states received through it (tick {states[-1]}); ticks {run['loop']['ticks']}, "
        f"offered {sink['offered']}, dropped {sink['dropped']}, published state {sink['published']['state']} of which unmatched {sink['unmatched']['state']}, put failures {sink['put_failures']}"
    )


@pytest.mark.timeout(90)
def test_the_rerun_viewer_killed_mid_run(tmp_path: Path) -> None:
    """Row "Rerun viewer killed": ``--rerun connect=URL`` to a rerun gRPC server the test runs
    (``rerun --serve-grpc``), SIGKILLed mid-run; the loop goes on, the saved .rrd keeps every tick."""
    rerun_executable()  # fails with the reason when the rerun CLI is missing
    port = free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    viewer = start_viewer(
        [
            "--serve-grpc",
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--server-memory-limit",
            "64MiB",
        ]
    )
    service = None
    try:
        wait_for_port("127.0.0.1", port, 20.0, viewer)
        config = run_config(tmp_path, None)
        service = start_cli(
            "run",
            str(config),
            "--duration",
            "6",
            "--rerun",
            "save",
            "--rerun",
            f"connect={url}",
            log=tmp_path / "run.log",
        )
        wait_until(
            lambda: _running_ticks(tmp_path) > 100 or service.poll() is not None,
            30.0,
            what="the loop to stream to the viewer",
        )
        assert service.poll() is None, (tmp_path / "run.log").read_text()
        os.killpg(viewer.pid, signal.SIGKILL)  # start_viewer gave it a process group of its own
        viewer.wait(10)
        killed_at = _running_ticks(tmp_path)
        assert _finished(service, tmp_path / "run.log", 40) == 0, (tmp_path / "run.log").read_text()
    finally:
        if service is not None:
            stop_process(service)
        stop_viewer(viewer)
    log = (tmp_path / "run.log").read_text()
    assert "Traceback" not in log
    _, run = _results(tmp_path)
    sink = run["sinks"]["rerun"]
    _assert_every_tick_accounted(run, sink, 600)
    # the file keeps every tick handed over; the stream to the dead viewer fails its last flush, counted
    assert sink["file_rows"] == sink["handled"] and sink["errors"] <= 1
    assert sink["errors"] == 0 or sink["last_error"].startswith("flush:")
    assert_motor_safe(run["emulator"], MAX_COMMAND)
    print(
        f"viewer killed near tick {killed_at}; ticks {run['loop']['ticks']}, offered {sink['offered']}, dropped {sink['dropped']}, "
        f"file rows {sink['file_rows']}, errors {sink['errors']}, last error {sink['last_error']}"
    )
