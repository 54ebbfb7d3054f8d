"""Calibration of the confidence intervals, and their cost per tick.

Coverage: seeded offline runs of the service's pipeline (``configs/pme1r_demo.yaml``, its own
excitation with the seed changed) on the emulator's physics, quantised encoder and velocity noise
included; the share of runs whose final interval at the configured level holds the emulator's true
rigid parameters, per parameter. ``stiff`` (link stiffness 1e4 Nm/rad) is inside the model class;
``flexible`` (the default 15 Nm/rad link, a 4 Hz resonance) only approximately.

Cost: the median time of :meth:`Confidence.update` per tick over a run's worth of recorded ticks,
the once-per-block fit included (averaged over the ticks).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.confidence import Confidence, ConfidenceSettings
from pieso_hil.core.formula import compile_vector
from pieso_hil.core.observer import PIESO, ObserverDiverged
from pieso_hil.runtime.wiring import build_pipeline
from sim.config import load_emulator_config
from sim.pme1r import LinearModes, PME1RParams, state_matrices

#: the stiff link (~650 rad/s) and the shipped one; both linear, so solved exactly (no substep)
LINKS = {"stiff": {"link_stiffness": 1e4}, "flexible": {}}


class BatchPhysics:
    """:class:`PME1RPhysics` for many runs at once (same parameters, Coulomb friction 0): the same
    exact step (:class:`sim.pme1r.LinearModes`) applied to every run's state, so 50 runs cost
    about what one does. A test checks it against :class:`PME1RPhysics` sample by sample."""

    def __init__(self, params: PME1RParams, runs: int, seed: int) -> None:
        if params.motor_coulomb or params.load_coulomb:
            raise ValueError("BatchPhysics has no Coulomb friction")
        modes = LinearModes.of(*state_matrices(params))
        if modes is None:
            raise ValueError("BatchPhysics: the link's modes are too close to a double root")
        self.params = params
        self._modes = modes
        self._x = np.zeros((4, runs))
        self._rng = np.random.default_rng(seed)

    def advance(self, u_volts: np.ndarray, dt: float) -> None:
        p = self.params
        torque = p.torque_per_volt * (
            np.clip(u_volts, -p.voltage_limit, p.voltage_limit) + p.amplifier_offset
        )
        phi, gamma = self._modes.step(dt)
        self._x = phi @ self._x + np.outer(gamma, torque)

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        resolution = p.encoder_resolution
        position = np.round(self._x[0] / resolution) * resolution
        return position, self._x[1] + self._rng.normal(0.0, p.velocity_noise, self._x.shape[1])


def coverage(link: str, seeds: int, seconds: float = 60.0, first_seed: int = 0) -> dict[str, Any]:
    """Runs of ``seconds`` s, excitation seeds ``first_seed ..``: coverage per parameter, verdicts.

    Every run is the service's pipeline (``build_pipeline``) on its own plant copy, fed sample by
    sample as :func:`pieso_hil.offline.emulated.identify_offline` does.
    """
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant.model_copy(
        update=LINKS[link]
    )
    names = list(config.observer.run_settings().parameter_names)
    theta_true = np.asarray(params.rigid_parameters())
    pipelines = []
    for seed in range(first_seed, first_seed + seeds):
        excitation = config.excitation.model_copy(update={"seed": seed})
        pipelines.append(build_pipeline(config.model_copy(update={"excitation": excitation})))
    physics = BatchPhysics(params, seeds, seed=first_seed)
    dt = config.drive.sample_period_s
    diverged = [False] * seeds
    position, velocity = physics.measure()
    commands = np.array(
        [
            p.on_sample(0.0, float(x), float(v), None)
            for p, x, v in zip(pipelines, position, velocity)
        ]
    )
    for j in range(round(seconds / dt)):
        physics.advance(commands, dt)
        position, velocity = physics.measure()
        for i, pipeline in enumerate(pipelines):
            if diverged[i]:
                continue
            try:
                commands[i] = pipeline.on_sample(
                    (j + 1) * dt, float(position[i]), float(velocity[i]), dt
                )
            except ObserverDiverged:
                diverged[i], commands[i] = True, 0.0
    held = np.zeros(len(names))
    fitted = 0
    verdicts: dict[str, int] = {}
    relative_half_width: list[float] = []
    for pipeline, lost in zip(pipelines, diverged):
        ident = pipeline.identification
        verdicts[ident.verdict] = verdicts.get(ident.verdict, 0) + 1
        fit = None if ident.confidence is None else ident.confidence.intervals
        if fit is None or lost:
            continue
        fitted += 1
        value = ident.observer.theta_hat
        half_width = fit.half_width_at(value)
        held += np.abs(value - theta_true) <= half_width
        relative_half_width.append(float(np.linalg.norm(half_width) / np.linalg.norm(value)))
    return {
        "link": link,
        "runs": seeds,
        "fitted": fitted,
        "seconds": seconds,
        "level": config.identification.confidence_level,
        "coverage": {n: (float(h) / fitted if fitted else None) for n, h in zip(names, held)},
        "verdicts": verdicts,
        "median_relative_half_width": statistics.median(relative_half_width)
        if relative_half_width
        else None,
    }


def cost_per_tick(ticks: int = 6000, repeats: int = 5) -> dict[str, Any]:
    """Median over ``repeats`` of the mean time of one ``update`` (k = 3, m = 3), us; beside it the
    demo observer's step at the same moment (a shared machine's load scales both)."""
    rng = np.random.default_rng(0)
    u = rng.choice([-0.5, 0.5], ticks)
    psi = np.column_stack([u, rng.normal(0, 10, ticks), np.ones(ticks)])
    delta = rng.normal(0, 1, ticks)
    theta = np.array([25.3, -1.54, -0.5])
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    means, observer_means = [], []
    for _ in range(repeats):
        confidence = Confidence(ConfidenceSettings(), 3, 10.0, 3)
        started = time.perf_counter()
        for j in range(ticks):
            confidence.update(j * 0.01, psi[j], theta, float(delta[j]), 0.01)
        means.append((time.perf_counter() - started) / ticks * 1e6)
        observer = PIESO(
            config.observer.run_settings(),
            compile_vector(config.observer.regressor or [], 2, "observer.regressor"),
        )
        started = time.perf_counter()
        for j in range(ticks):
            observer.step(0.001 * j, float(u[j]), 0.01)
        observer_means.append((time.perf_counter() - started) / ticks * 1e6)
    return {
        "ticks": ticks,
        "repeats": repeats,
        "mean_us_per_tick": statistics.median(means),
        "observer_step_mean_us": statistics.median(observer_means),
        "budget_us": 20.0,
    }


def main(seeds: int = 50, seconds: float = 60.0) -> dict[str, Any]:
    results: dict[str, Any] = {"cost": cost_per_tick(600 if seeds < 5 else 6000)}
    cost = results["cost"]
    print(
        f"confidence: {cost['mean_us_per_tick']:.1f} us per tick (budget 20 us;"
        f" observer step {cost['observer_step_mean_us']:.1f} us)"
    )
    for link in LINKS:
        table = coverage(link, seeds, seconds)
        results[link] = table
        shares = "  ".join(
            f"{n} {c:.0%}" if c is not None else f"{n} -" for n, c in table["coverage"].items()
        )
        print(
            f"confidence coverage, {link} link, {table['fitted']}/{seeds} runs of {seconds:g} s:"
            f" {shares}; verdicts {table['verdicts']}"
        )
    return results


if __name__ == "__main__":
    import sys

    main(seeds=int(sys.argv[1]) if len(sys.argv) > 1 else 50)
