"""Where the service's tick goes, per drive: the loop thread's CPU time in each part of the tick.

``pieso-hil run``'s :class:`~pieso_hil.runtime.service.Service` with 1 and N in-process PME1R
drives (``bench/several_drives.py``'s in-process rig, the observer bank on), its tick's parts
wrapped for the run: each wrapper adds the loop thread's CPU time (``time.thread_time_ns``) spent
in its call. The parts nest: ``Identification.stepped`` (everything a sample adds to the evidence)
holds the confidence's and the excitation monitor's updates. A wrapper costs about a microsecond a
call, so the parts read a little high; the tick's own figure is run.json's, of the same run.
"""

from __future__ import annotations

import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can

from bench import several_drives
from pieso_hil.core import confidence, identification, observer, pipeline
from pieso_hil.runtime import axis, banked
from pieso_hil.runtime.service import Service

#: (owner, method, what it is): the tick's parts, outermost first
PARTS: tuple[tuple[type, str, str], ...] = (
    (axis.Axis, "drain", "drain the bus, decode, checks (per drive)"),
    (axis.Axis, "begin", "a sample's state check and dating"),
    (banked.BankedAxes, "_step", "the observer bank's step (per round)"),
    (observer.PIESO, "step", "a single observer's step"),
    (pipeline.Identification, "stepped", "the evidence a sample adds (all below)"),
    (confidence.Confidence, "update", "  confidence: filtered regression, blocks, fits"),
    (identification.ExcitationMonitor, "update", "  excitation monitor"),
    (observer.PIESO, "interval_evidence", "  the interval's measured regressor"),
    (identification.ConvergenceMonitor, "update", "  convergence monitor"),
    (axis.Axis, "update", "decide the command (excitation, clamp, wire value)"),
    (axis.Axis, "write", "encode and send the command"),
    (axis.Axis, "publish", "the snapshot for the sinks"),
    (axis.Axis, "apply_control", "remote requests"),
)


@contextmanager
def _wrapped(thread: threading.Thread) -> Iterator[tuple[Counter[str], Counter[str]]]:
    """Every part wrapped for ``thread``'s calls: (ns spent, calls) per part, restored after."""
    spent: Counter[str] = Counter()
    calls: Counter[str] = Counter()
    originals: list[tuple[type, str, Callable[..., Any]]] = []

    def wrap(owner: type, name: str) -> Callable[..., Any]:
        original = getattr(owner, name)
        label = f"{owner.__name__}.{name}"

        def timed(*args: Any, **kwargs: Any) -> Any:
            if threading.current_thread() is not thread:
                return original(*args, **kwargs)
            began = time.thread_time_ns()
            try:
                return original(*args, **kwargs)
            finally:
                spent[label] += time.thread_time_ns() - began
                calls[label] += 1

        originals.append((owner, name, original))
        return timed

    for owner, name, _ in PARTS:
        setattr(owner, name, wrap(owner, name))
    try:
        yield spent, calls
    finally:
        for owner, name, original in originals:
            setattr(owner, name, original)


def measure(drives: int, seconds: float) -> dict[str, Any]:
    """One run of ``drives`` in-process drives (bank on): run.json's tick and each part's CPU."""
    with tempfile.TemporaryDirectory() as name:
        config = several_drives._in_process_config(drives, Path(name), "on")
        with _wrapped(threading.current_thread()) as (spent, calls):
            outcome = Service(config, duration_s=seconds).run()
    loop = outcome.run["loop"]
    ticks = max(1, loop["ticks"])
    parts = {
        f"{owner.__name__}.{name}": {
            "what": what,
            "us_per_tick": spent[f"{owner.__name__}.{name}"] / ticks / 1e3,
            "calls_per_tick": calls[f"{owner.__name__}.{name}"] / ticks,
        }
        for owner, name, what in PARTS
    }
    return {
        "drives": drives,
        "seconds": seconds,
        "reason": outcome.reason,
        "tick_cpu_p50_us": loop["tick_cpu_p50_us"],
        "parts": parts,
    }


def python_can_per_drive_us(frames: int = 5000) -> dict[str, float]:
    """python-can's own cost of a drive's tick on this rig's interface: one command frame sent on a
    virtual bus another bus listens on (the emulator's), one feedback frame received, us each."""
    channel = "bench-tick-phases-floor"
    loop = can.Bus(interface="virtual", channel=channel)
    drive = can.Bus(interface="virtual", channel=channel)
    try:
        command = can.Message(arbitration_id=0x201, data=bytes(5), is_extended_id=False)
        began = time.perf_counter()
        for _ in range(frames):
            loop.send(command)
        send = (time.perf_counter() - began) / frames
        began = time.perf_counter()
        for _ in range(frames):
            drive.recv(0.0)
        receive = (time.perf_counter() - began) / frames
    finally:
        loop.shutdown()
        drive.shutdown()
    return {"send_us": send * 1e6, "receive_us": receive * 1e6}


def main(drive_counts: tuple[int, ...] = (1, 16), seconds: float = 10.0) -> dict[str, Any]:
    rows = [measure(n, seconds) for n in drive_counts]
    floor = python_can_per_drive_us()
    print(
        f"Where the tick goes (in-process PME1R drives, observer bank on, {seconds:g} s each;"
        " loop thread CPU per tick, and per drive):"
    )
    header = "".join(f" | {r['drives']:>3} drives: tick, per drive" for r in rows)
    print(f"  {'part':<52}{header}")
    print(
        f"  {'the tick (run.json, p50)':<52}"
        + "".join(
            f" | {r['tick_cpu_p50_us']:>12.0f} {r['tick_cpu_p50_us'] / r['drives']:>11.0f}"
            for r in rows
        )
    )
    for owner, name, what in PARTS:
        label = f"{owner.__name__}.{name}"
        cells = "".join(
            f" | {r['parts'][label]['us_per_tick']:>12.0f}"
            f" {r['parts'][label]['us_per_tick'] / r['drives']:>11.1f}"
            for r in rows
        )
        print(f"  {what:<52}{cells}")
    one = rows[0]["tick_cpu_p50_us"] / rows[0]["drives"]
    per_drive = floor["send_us"] + floor["receive_us"]
    print(
        f"  python-can alone, a drive's frames a tick (virtual bus: send one {floor['send_us']:.1f} us,"
        f" receive one {floor['receive_us']:.1f} us): {per_drive:.1f} us; the target (32 drives at"
        f" most 4 x one drive's {one:.0f} us tick) leaves a further drive {3 * one / 31:.1f} us"
    )
    return {
        "rows": rows,
        "python_can_per_drive": floor,
        "budget_per_further_drive_us": 3 * one / 31,
    }
