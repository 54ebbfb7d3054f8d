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
