"""Helpers for the tests on a kernel vcan0: the emulator process, guest-rate configs, the interface.

In the QEMU guest (``../shared/vcan-vm``) Python runs 20 to 60 times slower than natively
(``tools/vcan-lane`` slows it on purpose, docs/reliability-on-slow-machines.md), so the configs
written here lower the feedback and loop rates, coarsen the emulator's physics and widen every
time-out (see ``guest_emulator_config`` and ``guest_run_configs``).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import yaml

from sim.emulator import ControlCodec
from tests.conftest import CONFIGS, REPO

CHANNEL = os.environ.get("VCAN", "vcan0")
BIN = REPO / ".venv" / "bin"
#: Python processes start in 2 to 8 s in the guest (up to 25 s slowed); every wait on one, and
#: every wait for an event that is not the subject of its test, gets this much.
START_TIMEOUT = 60.0

#: The guest's rate: 25 Hz (40 ms), for the emulator's feedback, the drivers' period and the
#: service's loop. At 100 Hz a tick computes for 5.8 ms (p50) and up to 150 ms in the guest, the
#: drive's 100 ms watchdog trips within the first second; at 25 Hz 250 ticks of 10 s completed
#: with none lost (compute p50 9 ms, max 0.4 s, lateness p99 90 ms).
GUEST_RATE_HZ = 25.0
GUEST_PERIOD_S = 1.0 / GUEST_RATE_HZ
#: s, the emulated drive's command watchdog in the guest (shipped: 0.1 s). A slowed guest stalls
#: its processes for up to ~1 s (a results write, a second process starting), and CI's guest once
#: tripped a 2 s watchdog 1.5 s into a run; the tests about the watchdog assert it relative to this
#: value.
GUEST_WATCHDOG_S = 4.0
#: s the drivers and ``pieso-hil run`` wait for the emulated drive to confirm an enable
#: (``drive.activate_timeout_s``; shipped 1 s): the guest's emulator answers within a period
#: when it keeps up, seconds late when it does not.
GUEST_ACTIVATE_TIMEOUT_S = 20.0
#: s for a test that starts pieso-sim, a run and a replay in the slowed guest: each process's
#: imports alone take tens of seconds there (pytest's default of 300 s is the suite's)
GUEST_RUN_TEST_TIMEOUT_S = 1200


def have_vcan(channel: str = CHANNEL) -> bool:
    """True if a CAN_RAW socket can bind to ``channel`` (the kernel has CAN and the interface exists)."""
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
        return True
    except (OSError, AttributeError):
        return False


def vcan_bus(**extra: Any) -> dict[str, Any]:
    """python-can arguments for the socketcan interface on :data:`CHANNEL`."""
    return {"interface": "socketcan", "channel": CHANNEL, **extra}


def ip_link(state: str) -> None:
    """``ip link set CHANNEL up|down`` (root, as in the guest)."""
    subprocess.run(
        ["ip", "link", "set", CHANNEL, state], check=True, capture_output=True, text=True
    )


def sim_status(wire: can.BusABC, codec: ControlCodec) -> dict[str, Any] | None:
    """The newest SimStatus frame queued on ``wire``, decoded; None if none."""
    newest = None
    while (frame := wire.recv(0.0)) is not None:
        if frame.is_extended_id and codec.name_of(frame) == "SimStatus":
            newest = frame
    return None if newest is None else codec.decode(newest)[1]


@contextlib.contextmanager
def transmit_queue_full() -> Iterator[None]:
    """Every send on the interface fails with ENOBUFS (a root pfifo qdisc of limit 0) until exit."""
    subprocess.run(
        ["tc", "qdisc", "add", "dev", CHANNEL, "root", "pfifo", "limit", "0"],
        check=True,
        capture_output=True,
        text=True,
    )
    try:
        yield
    finally:
        subprocess.run(
            ["tc", "qdisc", "del", "dev", CHANNEL, "root"],
            check=True,
            capture_output=True,
            text=True,
        )


def readable(fd: int, timeout: float) -> bool:
    """True if ``fd`` has something to read within ``timeout`` s."""
    return bool(select.select([fd], [], [], timeout)[0])


@dataclass
class SimProcess:
    """A running ``pieso-sim``: its process, its ``started`` line and, after stop, its final stats."""

    process: subprocess.Popen[str]
    started: dict[str, Any]
    stats: dict[str, Any] = field(default_factory=dict)
    returncode: int | None = None


def _read_line(process: subprocess.Popen[str], timeout: float) -> str:
    assert process.stdout is not None
    if not readable(process.stdout.fileno(), timeout):
        raise AssertionError(f"pieso-sim printed nothing within {timeout} s")
    return process.stdout.readline()


@contextlib.contextmanager
def sim_process(config: Path, log: Path) -> Iterator[SimProcess]:
    """``pieso-sim --config CONFIG`` until the block ends; then SIGTERM and its final stats line."""
    with open(log, "w") as stderr:
        process = subprocess.Popen(
            [str(BIN / "pieso-sim"), "--config", str(config)],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
        )
    sim = SimProcess(process, {})
    try:
        line = _read_line(process, START_TIMEOUT)
        assert line, f"pieso-sim exited {process.wait()}: {log.read_text()}"
        sim.started = json.loads(line)
        assert sim.started["event"] == "started", line
        yield sim
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            out, _ = process.communicate(timeout=START_TIMEOUT)
        except subprocess.TimeoutExpired:
            process.kill()
            out, _ = process.communicate()
        lines = [json.loads(text) for text in out.splitlines() if text.startswith("{")]
        sim.returncode = process.returncode
        sim.stats = lines[-1] if lines and lines[-1].get("event") == "stopped" else {}


def guest_emulator_config(tmp_path: Path, base: str, **changes: dict[str, Any]) -> Path:
    """``configs/emulator/BASE`` on vcan0 at the guest's rate and watchdog."""
    timing = {
        "sample_period": GUEST_PERIOD_S,
        "watchdog_timeout": GUEST_WATCHDOG_S,
        **changes.pop("timing", {}),
    }
    return emulator_config(tmp_path, base, timing=timing, **changes)


def emulator_config(tmp_path: Path, base: str, **changes: dict[str, Any]) -> Path:
    """``configs/emulator/BASE`` on vcan0 with the given sections updated, written into ``tmp_path``."""
    document = yaml.safe_load((CONFIGS / "emulator" / base).read_text())
    document["bus"] = vcan_bus()
    for section, values in changes.items():
        document.setdefault(section, {}).update(values)
    path = tmp_path / f"emulator-{base}"
    path.write_text(yaml.safe_dump(document))
    return path


def guest_run_configs(tmp_path: Path, *, max_send_failures: int = 3) -> tuple[Path, Path]:
    """(emulator YAML, run YAML): the shipped vcan pair at :data:`GUEST_RATE_HZ`, generous time-outs.

    Emulator: :func:`guest_emulator_config`. Run: the same sample period and loop rate, stale
    feedback allowed as long as the drive's watchdog (:data:`GUEST_WATCHDOG_S`), 20 s for the first
    feedback and for the enable, results rewritten every 2 s.
    """
    emulator = guest_emulator_config(tmp_path, "pme1r_vcan.yaml")
    document = yaml.safe_load((CONFIGS / "pme1r_vcan.yaml").read_text())
    document["drive"].update(
        sample_period_s=GUEST_PERIOD_S, activate_timeout_s=GUEST_ACTIVATE_TIMEOUT_S
    )
    document["loop"] = {"rate_hz": GUEST_RATE_HZ}
    stale_ticks = round(GUEST_WATCHDOG_S * GUEST_RATE_HZ)
    document["safety"].update(
        feedback_timeout_ticks=stale_ticks,
        first_feedback_timeout_s=20.0,
        max_send_failures=max_send_failures,
    )
    document["identification"] = {"validation_window_s": 5.0}
    document["results"] = {"dir": str(tmp_path / "runs"), "periodic_s": 2.0}
    run = tmp_path / "run.yaml"
    run.write_text(yaml.safe_dump(document))
    return emulator, run


def run_folder(root: Path) -> Path:
    """The one run folder under ``root``."""
    (folder,) = [p for p in root.iterdir() if p.is_dir()]
    return folder


def pieso_hil(*args: str, timeout: float = 600.0) -> subprocess.CompletedProcess[str]:
    """``pieso-hil ARGS`` to completion, output captured."""
    return subprocess.run(
        [str(BIN / "pieso-hil"), *args],
        check=False,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
