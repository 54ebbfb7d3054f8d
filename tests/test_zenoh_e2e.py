"""``pieso-hil run`` with the Zenoh sink against the emulator, and the Zenoh CLI clients, each a
real process on 127.0.0.1 (run under tools/isolated: loopback only, multicast scouting off)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from pieso_hil.sinks.zenoh.keys import matching
from tests.test_zenoh_helpers import (
    PYTHON,
    REPO,
    client_session,
    free_port,
    loopback_json5,
    read_json,
    run_config,
    run_dir_of,
    start_cli,
    stop_process,
    wait_until,
)

DRIVE = "pme1r-demo"
ZENOH_CONFIGS = REPO / "configs" / "zenoh"


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PYTHON, "-m", "pieso_hil", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _finished(process: subprocess.Popen, log: Path, timeout: float) -> int:
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        stop_process(process)
        raise AssertionError(
            f"{process.args} did not end within {timeout} s:\n{log.read_text()}"
        ) from None


def _results(tmp_path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    run_dir = run_dir_of(tmp_path)
    assert run_dir is not None
    return yaml.safe_load((run_dir / "identified.yaml").read_text()), json.loads(
        (run_dir / "run.json").read_text()
    )


def _values(identified: dict[str, Any]) -> list[float]:
    return [identified["parameters"][name]["value"] for name in identified["parameter_names"]]


def _running_ticks(tmp_path: Path) -> int:
    run_dir = run_dir_of(tmp_path)
    document = read_json(run_dir / "run.json") if run_dir else None
    return int(document["loop"]["ticks"]) if document else 0


def _ask(session: Any, key: str, payload: str | None = None) -> dict[str, Any]:
    querier = session.declare_querier(key, timeout=5.0)
    wait_until(lambda: matching(querier), 15.0, what=f"a queryable on {key}")
    replies = [
        r for r in (querier.get(payload=payload) if payload else querier.get()) if r.ok is not None
    ]
    querier.undeclare()
    assert len(replies) == 1
    return json.loads(replies[0].ok.payload.to_bytes())


def test_watcher_receives_the_state_and_the_final_params_of_a_10s_run(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh = {"config": str(loopback_json5(tmp_path / "z.json5", port)), "wait_for_subscriber_s": 20}
    summary = tmp_path / "watch.json"
    # the watcher first: it keeps retrying until the service listens
    watcher = start_cli(
        "watch",
        DRIVE,
        "--connect",
        endpoint,
        "--exit-when-finished",
        "--timeout",
        "60",
        "--summary",
        str(summary),
        log=tmp_path / "watch.log",
    )
    service = start_cli(
        "run", str(run_config(tmp_path, zenoh)), "--duration", "10", log=tmp_path / "run.log"
    )
    assert _finished(service, tmp_path / "run.log", 60) == 0, (tmp_path / "run.log").read_text()
    assert _finished(watcher, tmp_path / "watch.log", 20) == 0, (tmp_path / "watch.log").read_text()
    identified, run = _results(tmp_path)
    seen = json.loads(summary.read_text())["drives"][DRIVE]
    ticks = run["loop"]["ticks"]
    assert ticks == 1000
    sink = run["sinks"]["zenoh"]
    # a tick skipped by the clock (missed deadline) is offered to no sink; every tick run is
    offered = run["loop"]["ticks_run"]
    assert (
        sink["offered"] == offered
        and sink["handled"] + sink["dropped"] == offered
        and sink["published"]["state"] == offered - sink["dropped"]
    )
    assert seen["state_received"] >= 0.95 * ticks, (
        seen
    )  # of the 1000 a 10 s run has, not only of those run
    final = seen["params"]
    assert final["final"] is True and final["names"] == identified["parameter_names"]
    assert final["theta_hat"] == pytest.approx(_values(identified), rel=1e-12, abs=1e-12)
    assert seen["status"]["final"] is True and seen["status"]["reason"] == "completed"
    print(
        f"state received {seen['state_received']}/{ticks}; offer {sink['offer_mean_us']} us mean; put max {sink['put_max_us']} us"
    )


def test_remote_control_query_result_and_stop(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh = {"config": str(loopback_json5(tmp_path / "z.json5", port))}
    service = start_cli(
        "run",
        str(run_config(tmp_path, zenoh, control={"enabled": True})),
        "--duration",
        "60",
        log=tmp_path / "run.log",
    )
    try:
        with client_session(port) as session:
            params: list[dict[str, Any]] = []
            session.declare_subscriber(
                f"pieso/{DRIVE}/params", lambda s: params.append(json.loads(s.payload.to_bytes()))
            )
            assert (
                _ask(session, f"pieso/{DRIVE}/control/excitation", '{"amplitude": 1.0}')["accepted"]
                is True
            )
            refused = _ask(session, f"pieso/{DRIVE}/control/excitation", '{"amplitude": 5.0}')
            assert (
                refused["accepted"] is False
                and refused["reason"] == "excitation.amplitude: 5 V exceeds safety.max_command 2 V"
            )
            assert _ask(session, f"pieso/{DRIVE}/control/resume", "not json")["accepted"] is False
            assert _ask(session, f"pieso/{DRIVE}/control/freeze")["accepted"] is True
            wait_until(
                lambda: params and params[-1]["adapting"] is False,
                10.0,
                what="params to show the freeze",
            )
            # frozen: theta_hat no longer moves, so the result now is the result at the end
            query = _cli("query", "result", DRIVE, "--connect", endpoint, "--json")
            assert query.returncode == 0, query.stderr
            cli_refusal = _cli(
                "query", "control", DRIVE, "excitation", '{"amplitude": 3}', "--connect", endpoint
            )
            assert (
                cli_refusal.returncode == 1 and "exceeds safety.max_command" in cli_refusal.stdout
            )
            stop = _cli("query", "control", DRIVE, "stop", "--connect", endpoint)
            assert stop.returncode == 0 and json.loads(stop.stdout)["accepted"] is True, (
                stop.stdout + stop.stderr
            )
        _finished(service, tmp_path / "run.log", 20)
    finally:
        stop_process(service)
    identified, run = _results(tmp_path)
    assert run["reason"] == "remote stop" and run["fault"] is None
    assert run["emulator"]["last_command"] == 0.0 and run["emulator"]["enabled"] is False
    assert [entry["command"] for entry in run["control"]] == ["excitation", "freeze", "stop"]
    assert run["sinks"]["zenoh"]["queries"]["control_refused"] == 3
    remote = json.loads(query.stdout)
    assert remote["parameter_names"] == identified["parameter_names"]
    assert _values(remote) == pytest.approx(_values(identified), rel=1e-12, abs=1e-12)


def test_no_peer_the_loop_runs_every_tick(tmp_path: Path) -> None:
    zenoh = {"config": str(loopback_json5(tmp_path / "z.json5", free_port()))}
    service = start_cli(
        "run", str(run_config(tmp_path, zenoh)), "--duration", "3", log=tmp_path / "run.log"
    )
    assert _finished(service, tmp_path / "run.log", 30) == 0, (tmp_path / "run.log").read_text()
    _, run = _results(tmp_path)
    sink = run["sinks"]["zenoh"]
    offered = run["loop"]["ticks_run"]
    assert (
        run["loop"]["ticks"] == 300
        and sink["offered"] == offered
        and sink["handled"] + sink["dropped"] == offered
        and sink["errors"] == 0
    )


# A stuck, then killed, subscriber: tests/faults/test_sink_faults.py (the fault matrix).


def test_watch_and_query_say_so_when_nothing_answers(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    watch = _cli("watch", "--connect", endpoint, "--timeout", "1")
    assert (
        watch.returncode == 1
        and "nothing published on pieso/*/state, pieso/*/params, pieso/*/status within 1 s"
        in watch.stderr
    )
    query = _cli("query", "result", DRIVE, "--connect", endpoint, "--timeout", "1")
    assert (
        query.returncode == 1 and f"no reply from pieso/{DRIVE}/result within 1 s" in query.stderr
    )
    bad = _cli("query", "result", "pieso/**", "--connect", endpoint)
    assert bad.returncode == 3 and "no wildcards" in bad.stderr


def test_watch_ends_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    watcher = start_cli(
        "watch",
        "--connect",
        f"tcp/127.0.0.1:{free_port()}",
        "--timeout",
        "60",
        "--summary",
        str(tmp_path / "s.json"),
        log=tmp_path / "watch.log",
    )
    wait_until(
        lambda: (
            "Ctrl-C to stop" in (tmp_path / "watch.log").read_text() or watcher.poll() is not None
        ),
        20.0,
        what="the watcher to subscribe",
    )
    os.kill(watcher.pid, signal.SIGINT)
    assert _finished(watcher, tmp_path / "watch.log", 20) == 0, (tmp_path / "watch.log").read_text()
    assert json.loads((tmp_path / "s.json").read_text())["signal"] == "SIGINT"


def test_access_control_through_a_router(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = start_cli(
        "router",
        "--zenoh-config",
        str(ZENOH_CONFIGS / "acl_router.json5"),
        "--listen",
        endpoint,
        log=tmp_path / "router.log",
    )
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
        zenoh = {"config": str(ZENOH_CONFIGS / "acl_service.json5"), "connect": [endpoint]}
        service = start_cli(
            "run",
            str(run_config(tmp_path, zenoh, control={"enabled": True})),
            "--duration",
            "60",
            log=tmp_path / "run.log",
        )
        as_viewer = (
            "--zenoh-config",
            str(ZENOH_CONFIGS / "acl_viewer.json5"),
            "--connect",
            endpoint,
            "--client",
        )
        as_operator = (
            "--zenoh-config",
            str(ZENOH_CONFIGS / "acl_operator.json5"),
            "--connect",
            endpoint,
            "--client",
        )
        result = _cli("query", "result", DRIVE, *as_viewer, "--timeout", "15", "--json")
        assert result.returncode == 0 and json.loads(result.stdout)["drive"] == DRIVE, result.stderr
        denied = _cli("query", "control", DRIVE, "stop", *as_viewer, "--timeout", "2")
        assert (
            denied.returncode == 1 and f"no reply from pieso/{DRIVE}/control/stop" in denied.stderr
        )
        assert service.poll() is None
        allowed = _cli("query", "control", DRIVE, "stop", *as_operator, "--timeout", "15")
        assert allowed.returncode == 0 and json.loads(allowed.stdout)["accepted"] is True, (
            allowed.stdout + allowed.stderr
        )
        _finished(service, tmp_path / "run.log", 20)
    finally:
        if service is not None:
            stop_process(service)
        assert stop_process(router) == 0
    _, run = _results(tmp_path)
    assert run["reason"] == "remote stop" and [entry["command"] for entry in run["control"]] == [
        "stop"
    ]
    assert run["emulator"]["last_command"] == 0.0
