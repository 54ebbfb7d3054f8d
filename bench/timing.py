"""The loop's timing at 100 Hz and 1 kHz, with and without the real-time knobs, beside the machine's
own noise (a bare sleep loop), so the project's share can be told from the machine's."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pieso_hil.core.formula import compile_vector
from pieso_hil.core.observer import PIESO, ObserverSettings
from pieso_hil.runtime.clock import DeadlineClock, RealtimeSettings
from pieso_hil.runtime.clock import realtime as realtime_knobs


def bare_sleep(rate_hz: float, seconds: float) -> dict[str, float]:
    """``time.sleep`` to absolute deadlines with no work: the machine's own wake-up lateness."""
    period = 1.0 / rate_hz
    start = time.monotonic()
    lateness = []
    for k in range(1, int(seconds * rate_hz) + 1):
        deadline = start + k * period
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        lateness.append(time.monotonic() - deadline)
    p50, p99 = np.percentile(lateness, [50, 99])
    return {
        "lateness_p50_us": p50 * 1e6,
        "lateness_p99_us": p99 * 1e6,
        "late_by_a_period": int(np.sum(np.array(lateness) > period)),
    }


def loop(rate_hz: float, seconds: float, realtime: bool) -> dict[str, Any]:
    """The service's clock with a tick of the observer's work (one PIESO step, n = 2, k = 3)."""
    knobs = (
        RealtimeSettings(fifo_priority=50, lock_memory=True, freeze_gc=True)
        if realtime
        else RealtimeSettings()
    )
    settings = ObserverSettings(
        order=2,
        input_gain=0.0,
        bandwidth=10.0,
        gamma=(15.0, 1.0, 0.5),
        lower=(-1e3,) * 3,
        upper=(1e3,) * 3,
        law="normalized",
        max_rate=2.0,
    )
    observer = PIESO(settings, compile_vector(["u", "x2", "1"], 2, "psi"))
    clock = DeadlineClock(1.0 / rate_hz)
    ticks = int(seconds * rate_hz)
    with realtime_knobs(
        knobs
    ) as warnings:  # the process restored after it, as the service's run is
        clock.start()
        while clock.stats.ticks < ticks:
            lateness = clock.wait()
            k = clock.stats.ticks
            observer.step(0.01 * np.sin(0.01 * k), 0.1 if (k // 150) % 2 else -0.1, 1.0 / rate_hz)
            clock.done(lateness)
    summary = clock.stats.summary()
    return {
        k: summary[k]
        for k in (
            "lateness_p50_us",
            "lateness_p99_us",
            "overruns",
            "missed_deadlines",
            "compute_p50_us",
        )
    } | {"warnings": warnings}


def main(seconds: float = 60.0) -> dict[str, Any]:
    results: dict[str, Any] = {}
    print(
        f"Loop timing, {seconds:g} s each (lateness of the wake-up; overruns: work ended after the next deadline)"
    )
    for rate in (100.0, 1000.0):
        bare = bare_sleep(rate, seconds)
        results[f"{rate:g}Hz"] = {"bare_sleep": bare}
        print(
            f"  {rate:>6g} Hz  bare sleep loop   p50 {bare['lateness_p50_us']:8.0f} us  p99 {bare['lateness_p99_us']:8.0f} us  late by a period: {bare['late_by_a_period']}"
        )
        for realtime in (False, True):
            figures = loop(rate, seconds, realtime)
            label = "loop + RT knobs" if realtime else "loop"
            results[f"{rate:g}Hz"][label] = figures
            note = f"  (refused: {'; '.join(figures['warnings'])})" if figures["warnings"] else ""
            print(
                f"  {rate:>6g} Hz  {label:<17} p50 {figures['lateness_p50_us']:8.0f} us  p99 {figures['lateness_p99_us']:8.0f} us  overruns {figures['overruns']}, missed {figures['missed_deadlines']}{note}"
            )
    return results
