"""Cost of one observer step and throughput of the offline simulator."""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from pieso_hil.config import ScenarioConfig, load_config
from pieso_hil.core.formula import compile_scalar, compile_vector
from pieso_hil.core.observer import PIESO
from pieso_hil.offline.simulate import run_scenario
from sim.plant import RegressorPlant

PAPER = "configs/paper"
SIMULATED = ("table2_gamma0.1", "table3_gamma5", "table4_frequency")


def _recorded_samples(config: ScenarioConfig, count: int) -> list[tuple[float, float]]:
    """(y, u) of the scenario's plant, as the observer would receive them at the loop rate."""
    plant_cfg = config.plant
    plant = RegressorPlant(
        plant_cfg.order,
        plant_cfg.input_gain,
        plant_cfg.theta,
        compile_vector(plant_cfg.regressor, plant_cfg.order, "psi"),
    )
    input_fn = compile_scalar(plant_cfg.input, 0, "input")
    dt = 1.0 / config.simulation.rate_hz
    x = np.asarray(plant_cfg.x0 or [0.0] * plant_cfg.order, dtype=float)
    samples = []
    for j in range(count):
        u = input_fn(j * dt, ())
        x = plant.advance(j * dt, x, u, dt)
        samples.append((float(x[0]), u))
    return samples


def step_cost_us(
    config_name: str, batches: int = 200, batch: int = 500, sleeps: int = 1000
) -> dict[str, Any]:
    """Median and spread (p10, p90) of one ``PIESO.step`` on the scenario's own data, back to back,
    and its median over ``sleeps`` steps each after a 10 ms sleep, in us."""
    config = load_config(f"{PAPER}/{config_name}.yaml", ScenarioConfig)
    settings = config.observer_settings()
    observer = PIESO(
        settings,
        compile_vector(config.observer.regressor or config.plant.regressor, settings.order, "psi"),
    )
    dt = 1.0 / config.simulation.rate_hz
    samples = _recorded_samples(config, batches * batch)
    per_step = []
    for b in range(batches):
        chunk = samples[b * batch : (b + 1) * batch]
        started = time.perf_counter_ns()
        for y, u in chunk:
            observer.step(y, u, dt)
        per_step.append((time.perf_counter_ns() - started) / batch / 1e3)
    quantiles = statistics.quantiles(per_step, n=10)
    # As the loop runs it: one step per 10 ms period, the thread asleep in between. What the
    # machine does meanwhile (other threads, other tenants of the host) leaves the caches cold.
    after_sleep = []
    for y, u in samples[:sleeps]:
        time.sleep(0.01)
        started = time.perf_counter_ns()
        observer.step(y, u, dt)
        after_sleep.append((time.perf_counter_ns() - started) / 1e3)
    return {
        "n": settings.order,
        "k": settings.parameter_count,
        "median_us": statistics.median(per_step),
        "p10_us": quantiles[0],
        "p90_us": quantiles[-1],
        "after_10ms_sleep_median_us": statistics.median(after_sleep),
        "after_10ms_sleep_steps": len(after_sleep),
    }


def simulate_throughput(config_name: str) -> dict[str, Any]:
    config = load_config(f"{PAPER}/{config_name}.yaml", ScenarioConfig)
    run = run_scenario(config)
    samples = len(run.t) - 1
    return {"samples": samples, "wall_s": run.wall_s, "samples_per_s": samples / run.wall_s}


def main(batches: int = 200) -> dict[str, Any]:
    results: dict[str, Any] = {"step": {}, "simulate": {}}
    print(
        f"Observer step, PIESO.step in CPython (median of {batches} batches of 500 steps on the scenario's data)"
    )
    for name in ("table2_gamma0.1", "table3_gamma5"):
        figures = step_cost_us(name, batches=batches, sleeps=20 if batches < 20 else 1000)
        results["step"][name] = figures
        print(
            f"  n={figures['n']}, k={figures['k']} ({name:<16}) {figures['median_us']:6.2f} us  (p10 {figures['p10_us']:.2f}, p90 {figures['p90_us']:.2f});"
            f" after a 10 ms sleep {figures['after_10ms_sleep_median_us']:6.1f} us (median of {figures['after_10ms_sleep_steps']})"
        )
    print("Offline simulator: plant RK4 on 2 ms substeps + observer at 100 Hz")
    for name in SIMULATED[: 1 if batches < 20 else None]:
        figures = simulate_throughput(name)
        results["simulate"][name] = figures
        print(
            f"  {name:<18} {figures['samples_per_s']:8.0f} samples/s  ({figures['samples']} samples in {figures['wall_s']:.2f} s)"
        )
    return results
