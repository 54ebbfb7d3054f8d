"""Helpers of the Zenoh tests: loopback-only Zenoh configs on free ports, run configs against the
emulator, ``pieso-hil`` subprocesses stopped by PID, in-process client sessions."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from tests.emulator_helpers import free_port, stop_process, unique_channel, wait_until

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable

__all__ = [
    "REPO",
    "client_session",
    "free_port",
    "loopback_json5",
    "read_json",
    "run_config",
    "run_dir_of",
    "start_cli",
    "stop_process",
    "wait_until",
]


def loopback_json5(path: Path, port: int, mode: str = "peer") -> Path:
    """A Zenoh config that listens (peer) or connects (client) on 127.0.0.1:PORT only."""
    endpoints = (
        {"listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}
        if mode == "peer"
        else {"connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}, "listen": {"endpoints": []}}
    )
    document = {
        "mode": mode,
        **endpoints,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    path.write_text(json.dumps(document, indent=1), encoding="utf-8")
    return path


def run_config(
    tmp_path: Path, zenoh: dict[str, Any] | None, name: str = "run.yaml", **sections: Any
) -> Path:
    """configs/pme1r_demo.yaml with its own virtual channel, results under tmp_path and these sections."""
    data = yaml.safe_load((REPO / "configs" / "pme1r_demo.yaml").read_text())
    data["bus"]["channel"] = unique_channel("zenoh")
    emulator = yaml.safe_load((REPO / "configs" / "emulator" / "pme1r.yaml").read_text())
    emulator["timing"]["watchdog_timeout"] = 0.5  # s; the shared machine stalls processes at times
    (tmp_path / "emulator.yaml").write_text(yaml.safe_dump(emulator), encoding="utf-8")
    data["emulator"]["config"] = str(tmp_path / "emulator.yaml")
    data["results"] = {"dir": str(tmp_path / "runs"), "periodic_s": 0.5}
    data["sinks"] = {"status_line": "off"}
    # the machine is shared: a neighbour's burst of CPU must not read as a dead drive here (these
    # tests are about publishing; the watchdog has its own tests)
    data["safety"]["feedback_timeout_ticks"] = 25
    if zenoh is not None:
        data["sinks"]["zenoh"] = zenoh
    data.update(sections)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def start_cli(*args: str, log: Path) -> subprocess.Popen:
    """``python -m pieso_hil ARGS`` in the background, stdout and stderr to ``log``."""
    out = open(log, "wb")
    try:
        return subprocess.Popen(
            [PYTHON, "-m", "pieso_hil", *args],
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    finally:
        out.close()  # the child holds its own descriptor


@contextlib.contextmanager
def client_session(port: int, mode: str = "peer") -> Iterator[Any]:
    """An in-process Zenoh session connected to 127.0.0.1:PORT, not listening."""
    import zenoh

    config = zenoh.Config()
    for name, value in (
        ("mode", mode),
        ("listen/endpoints", []),
        ("connect/endpoints", [f"tcp/127.0.0.1:{port}"]),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
        (
            "connect/retry",
            {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2},
        ),
    ):
        config.insert_json5(name, json.dumps(value))
    session = zenoh.open(config)
    try:
        yield session
    finally:
        session.close()


def run_dir_of(tmp_path: Path) -> Path | None:
    """The run folder the service created under tmp_path/runs, once it exists."""
    found = sorted((tmp_path / "runs").glob("*/run.json")) if (tmp_path / "runs").exists() else []
    return found[-1].parent if found else None


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON file, or None while it does not exist yet (writes are atomic)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None


def test_generated_configs_listen_on_loopback_only(tmp_path: Path) -> None:
    from pieso_hil.sinks.zenoh.keys import listen_endpoints, load_config

    port = free_port()
    config = load_config(loopback_json5(tmp_path / "z.json5", port))
    assert listen_endpoints(config) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    client = load_config(loopback_json5(tmp_path / "c.json5", port, mode="client"))
    assert listen_endpoints(client) == []


@contextlib.contextmanager
def listening_session(config: Path) -> Iterator[Any]:
    """An in-process Zenoh session that listens where ``config`` says (the CLI's clients connect)."""
    import zenoh

    from pieso_hil.sinks.zenoh.keys import load_config

    session = zenoh.open(load_config(str(config)))
    try:
        yield session
    finally:
        session.close()


def test_query_ends_on_a_signal_with_its_exit_code(tmp_path: Path) -> None:
    """A query whose service never answers ends at once on SIGINT (130) or SIGTERM (143), one line
    on stderr. Before 2026-12-25 it waited out its --timeout, then said nothing and exited 0."""
    import signal
    import threading

    config = loopback_json5(tmp_path / "z.json5", free_port())
    asked = threading.Event()
    held: list[Any] = []  # the queries, kept: a query dropped unanswered ends the querier's wait

    def on_query(query: Any) -> None:
        held.append(query)
        asked.set()

    with listening_session(config) as session:
        session.declare_queryable("pieso/quiet/result", on_query)
        for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
            asked.clear()
            log = tmp_path / f"{sig.name}.log"
            args = ("query", "result", "quiet", "--zenoh-config", str(config), "--timeout", "300")
            process = start_cli(*args, log=log)
            try:
                wait_until(asked.is_set, 60.0, what="the query")
                process.send_signal(sig)
                assert process.wait(60) == code
            finally:
                stop_process(process)
            assert log.read_text().splitlines() == [
                f"pieso-hil query result: interrupted ({sig.name})"
            ]


def test_watch_refuses_a_bad_key_and_a_summary_it_cannot_write(tmp_path: Path) -> None:
    """One line and exit 3, before anything is watched. Before 2026-12-25: a traceback for the key;
    for the summary, a traceback at the end of the watch, what it received lost."""
    config = loopback_json5(tmp_path / "z.json5", free_port())
    common = ("--zenoh-config", str(config), "--timeout", "30")
    for args, line in (
        (
            ("--key", "pieso//state"),
            "pieso-hil: config error: --key 'pieso//state': not a key expression",
        ),
        (
            ("--summary", str(tmp_path / "no" / "such.json")),
            f"pieso-hil: config error: --summary {tmp_path / 'no' / 'such.json'}: no such folder",
        ),
    ):
        log = tmp_path / "watch.log"
        process = start_cli("watch", *args, *common, log=log)
        try:
            assert process.wait(60) == 3
        finally:
            stop_process(process)
        lines = log.read_text().splitlines()
        assert len(lines) == 1 and lines[0].startswith(line), lines


def test_watch_into_a_pipe_cuts_no_name(tmp_path: Path) -> None:
    """Not a terminal: the table is printed once at the end, as wide as it needs; before
    2026-12-25 it was cut to 80 columns, the drive's name and the values with it."""
    config = loopback_json5(tmp_path / "z.json5", free_port())
    name = "a-drive-with-a-rather-long-name-0123456789"
    status = {
        "schema": 1,
        "drive": name,
        "lifecycle": "closed",
        "final": True,
        "reason": "completed",
    }
    params = {
        "schema": 1,
        "drive": name,
        "names": ["b", "d"],
        "theta_hat": [24.86912345, -1.4928],
        "units": ["rad/s^2/V", "1/s"],
        "pe_rate_per_s": 0.25,
        "verdict": "converged",
    }
    log = tmp_path / "watch.log"
    with listening_session(config) as session:
        process = start_cli(
            "watch",
            "--zenoh-config",
            str(config),
            "--exit-when-finished",
            "--timeout",
            "120",
            log=log,
        )
        try:
            wait_until(lambda: "Ctrl-C to stop" in log.read_text(), 60.0, what="the watcher")
            while process.poll() is None:  # until it has both (a put before its link is lost)
                session.put(f"pieso/{name}/params", json.dumps(params))
                session.put(f"pieso/{name}/status", json.dumps(status))
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(0.2)
            assert process.returncode == 0
        finally:
            stop_process(process)
    text = log.read_text()
    assert name in text and "b 24.869 rad/s^2/V" in text and "closed (completed)" in text, text
