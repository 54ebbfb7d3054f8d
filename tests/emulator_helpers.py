"""Helpers for the emulator and driver tests: unique virtual channels, bounded waits, free ports."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import can

from sim.config import EmulatorConfig
from sim.emulator import Emulator

T = TypeVar("T")
_channels = itertools.count()


def unique_channel(prefix: str = "t") -> str:
    """A virtual-bus channel name no other test uses."""
    return f"{prefix}-{os.getpid()}-{next(_channels)}"


def wait_until(
    predicate: Callable[[], T], timeout: float, poll: float = 0.005, what: str = "condition"
) -> T:
    """Poll ``predicate`` until it returns something truthy; AssertionError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)  # polling interval of a bounded wait, not synchronisation


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def emulator_config(channel: str, **overrides: Any) -> EmulatorConfig:
    data: dict[str, Any] = {"bus": {"interface": "virtual", "channel": channel}}
    data.update(overrides)
    return EmulatorConfig.model_validate(data)


#: s, the emulated drive's command watchdog in real-time tests not about it: this shared 2-core
#: machine stalls a thread beyond the shipped 100 ms at times (CI saw a drive fault 0x1 mid-test),
#: and beyond 0.5 s under the load of other agents' suites and guests (issue 22)
TOLERANT_WATCHDOG_S = 2.0


@contextlib.contextmanager
def emulator_on(
    channel: str, *, realtime: bool = True, tolerant: bool = True, **overrides: Any
) -> Iterator[Emulator]:
    """An emulator on its own virtual bus instance on ``channel``; real-time thread if ``realtime``.

    In real time its command watchdog is :data:`TOLERANT_WATCHDOG_S` unless ``tolerant`` is False
    (the watchdog's own tests) or ``overrides`` set ``timing``; simulated time keeps the defaults.
    """
    if realtime and tolerant and "timing" not in overrides:
        overrides["timing"] = {"watchdog_timeout": TOLERANT_WATCHDOG_S}
    bus = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(emulator_config(channel, **overrides), bus)
    if realtime:
        emulator.start()
    try:
        yield emulator
    finally:
        emulator.stop()
        emulator.join(2.0)
        bus.shutdown()


@contextlib.contextmanager
def sniffer(channel: str) -> Iterator[can.BusABC]:
    """A passive virtual bus instance on ``channel`` that sees every frame the others send."""
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield bus
    finally:
        bus.shutdown()


def drain(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (frame := bus.recv(0.0)) is not None:
        frames.append(frame)
    return frames


def stop_process(process: subprocess.Popen, timeout: float = 15.0) -> int:
    """SIGTERM (then SIGKILL) the process we started, by its PID; its exit code."""
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(process.pid, signal.SIGCONT)
            os.kill(process.pid, signal.SIGTERM)
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGKILL)
        return process.wait(timeout)
