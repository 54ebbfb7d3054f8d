"""Tick CPU of N observers: one :class:`ObserverBank` against N single :class:`PIESO` steps."""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from pieso_hil.core.bank import ObserverBank
from pieso_hil.core.formula import compile_array_vector, compile_vector
from pieso_hil.core.observer import PIESO, ObserverSettings

TERMS = ["u", "x2", "1"]  # the drive model x2' = b u + d x2 + q (paper, Table 5)
DT = 0.01  # s: 100 Hz


def _settings(axis: int) -> ObserverSettings:
    return ObserverSettings(
        order=2,
        input_gain=0.0,
        bandwidth=30.0 + axis,
        gamma=(5.0, 5.0, 5.0),
        lower=(1.0, -100.0, -100.0),
        upper=(100.0, 0.0, 100.0),
        law="normalized",
    )


def _samples(axes: int, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """(y, u) per tick and axis: a first-order drive's position under a square-wave input."""
    rng = np.random.default_rng(axes)
    u = np.sign(np.sin(np.outer(np.arange(ticks) * DT, rng.uniform(0.5, 2.0, axes)))) * 0.5
    velocity = np.zeros(axes)
    y = np.zeros((ticks, axes))
    position = np.zeros(axes)
    b, d = rng.uniform(10.0, 40.0, axes), -rng.uniform(1.0, 10.0, axes)
    for j in range(ticks):
        velocity += DT * (b * u[j] + d * velocity)
        position += DT * velocity
        y[j] = position
    return y, u


def tick_cpu_us(axes: int, ticks: int, batch: int = 100) -> dict[str, Any]:
    """Median over batches of one tick's thread CPU (us), with the bank and with N singles."""
    settings = [_settings(i) for i in range(axes)]
    bank = ObserverBank(settings, compile_array_vector(TERMS, 2, "psi"))
    scalar = compile_vector(TERMS, 2, "psi")
    singles = [PIESO(s, scalar) for s in settings]
    y, u = _samples(axes, ticks)
    dt = np.full(axes, DT)
    y_rows, u_rows = y.tolist(), u.tolist()
    bank_us, singles_us = [], []
    for start in range(0, ticks - batch + 1, batch):
        began = time.thread_time_ns()
        for j in range(start, start + batch):
            bank.step(y[j], u[j], dt)
        bank_us.append((time.thread_time_ns() - began) / batch / 1e3)
        began = time.thread_time_ns()
        for j in range(start, start + batch):
            for single, y_i, u_i in zip(singles, y_rows[j], u_rows[j]):
                single.step(y_i, u_i, DT)
        singles_us.append((time.thread_time_ns() - began) / batch / 1e3)
    # the same estimates, or the figures compare different work
    np.testing.assert_allclose(bank.theta_hat, [s.theta_hat for s in singles], rtol=1e-9, atol=1e-9)
    bank_tick, singles_tick = statistics.median(bank_us), statistics.median(singles_us)
    return {
        "axes": axes,
        "batches": len(bank_us),
        "bank_tick_us": bank_tick,
        "singles_tick_us": singles_tick,
        "singles_over_bank": singles_tick / bank_tick,
        "bank_per_axis_us": bank_tick / axes,
        "singles_per_axis_us": singles_tick / axes,
    }


def main(axis_counts: tuple[int, ...] = (1, 4, 16, 32), ticks: int = 6000) -> dict[str, Any]:
    print(
        f"Observer bank: tick CPU (thread time, median of batches of 100 ticks; n=2, k=3, {ticks} ticks)"
    )
    print("  axes   bank tick   N singles   singles/bank   bank per axis   single per axis")
    runs = []
    for axes in axis_counts:
        figures = tick_cpu_us(axes, ticks)
        runs.append(figures)
        print(
            f"  {axes:4d}  {figures['bank_tick_us']:8.1f} us  {figures['singles_tick_us']:8.1f} us"
            f"  {figures['singles_over_bank']:11.1f}x  {figures['bank_per_axis_us']:11.2f} us"
            f"  {figures['singles_per_axis_us']:13.2f} us"
        )
    one = runs[0]["bank_tick_us"] if runs[0]["axes"] == 1 else None
    largest = runs[-1]
    ratio = largest["bank_tick_us"] / one if one else None
    if ratio is not None:
        print(f"  bank tick of {largest['axes']} axes / tick of 1: {ratio:.2f} (target <= 4)")
    return {"runs": runs, "largest_over_one": ratio}
