"""The service's identification pipeline on the emulator's physics in simulated time (no CAN, no clock).

Every sample goes through exactly what the live loop runs (:func:`pieso_hil.runtime.service.build_pipeline`
and the safety bound), so the defaults can be checked over many seeds and amplitudes in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pieso_hil.config import RunConfig
from pieso_hil.core.confidence import Intervals
from pieso_hil.core.observer import ObserverDiverged
from pieso_hil.runtime.wiring import build_pipeline
from sim.nonideal import NonIdealConfig, TransportDelay, make_physics
from sim.pme1r import PME1RParams

__all__ = ["OfflineResult", "identify_offline"]


@dataclass(frozen=True)
class OfflineResult:
    theta_true: np.ndarray
    theta_hat: np.ndarray  # (samples + 1, k) every sample
    t: np.ndarray  # s
    diverged_at: float | None
    verdict: str
    pipeline: Any = None  # the run's Pipeline, for its evidence (model check, validation)
    intervals: Intervals | None = None  # the confidence fit at the end
    position: np.ndarray | None = None  # rad, the measured position of every sample (as t)

    def relative_error(self, at_s: float | None = None) -> float:
        index = -1 if at_s is None else int(np.searchsorted(self.t, at_s - 1e-9))
        return float(
            np.linalg.norm(self.theta_hat[index] - self.theta_true)
            / np.linalg.norm(self.theta_true)
        )


def identify_offline(
    config: RunConfig,
    params: PME1RParams,
    duration_s: float,
    seed: int = 0,
    nonideal: NonIdealConfig | None = None,
    command_latency_s: float = 0.0,
    latency_seen: bool = False,
    sample_loss: float = 0.0,
) -> OfflineResult:
    """Run the pipeline of ``config`` against :class:`PME1RPhysics` (with ``nonideal``'s effects and
    feedback delay, :mod:`sim.nonideal`) for ``duration_s`` s.

    ``command_latency_s``: each command reaches the physics that long after the sample it answers
    (the one before it held until then), less than a sample period; ``latency_seen``: the pipeline
    is told it, as a live run's bus stamps tell it the part they see; ``sample_loss``: the share
    of samples lost on the way (seeded by ``seed``): the loop's tick then sends its command again,
    and the next sample ends an interval of two periods, as live."""
    if not 0.0 <= command_latency_s < config.drive.sample_period_s:
        raise ValueError(
            f"command latency must be in [0, a sample period), got {command_latency_s}"
        )
    if not 0.0 <= sample_loss < 1.0:
        raise ValueError(f"sample loss must be in [0, 1), got {sample_loss}")
    losses = np.random.default_rng([seed, 1]).random(
        int(round(duration_s / config.drive.sample_period_s))
    )
    nonideal = nonideal if nonideal is not None else NonIdealConfig()
    physics = make_physics(params, nonideal, seed=seed)
    delay = TransportDelay(nonideal.delay_ticks)
    pipeline = build_pipeline(config)
    dt = config.drive.sample_period_s
    steps = int(round(duration_s / dt))
    thetas = np.empty((steps + 1, pipeline.identification.observer.settings.parameter_count))
    position, velocity = delay.push(physics.measure())
    positions = np.empty(steps + 1)
    positions[0] = position
    told = command_latency_s if latency_seen else None
    command = pipeline.on_sample(0.0, position, velocity, None)
    before = 0.0
    thetas[0] = pipeline.identification.observer.theta_hat
    diverged_at = None
    interval, periods = 0.0, 0  # s and sample periods since the last sample taken
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(steps):
            if command_latency_s > 0.0:
                physics.advance(before, command_latency_s)
                physics.advance(command, dt - command_latency_s)
            else:
                physics.advance(command, dt)
            before = command
            position, velocity = delay.push(physics.measure())
            interval += dt
            periods += 1
            if losses[j] < sample_loss:  # the tick without a new sample sends its command again
                pipeline.sent(command)
                thetas[j + 1] = pipeline.identification.observer._theta
                positions[j + 1] = position
                continue
            try:
                now = (j + 1) * dt
                pipeline.observe(now, position, velocity, interval, periods=periods)
                interval, periods = 0.0, 0
                command = pipeline.decide(now, position, velocity)
                pipeline.sent(command, told)
            except ObserverDiverged:
                diverged_at = (j + 1) * dt
                thetas = thetas[: j + 1]
                break
            thetas[j + 1] = pipeline.identification.observer._theta
            positions[j + 1] = position
    t = np.arange(len(thetas)) * dt
    ident = pipeline.identification
    intervals = None if ident.confidence is None else ident.confidence.intervals
    theta_true = np.asarray(physics.rigid_parameters())
    return OfflineResult(
        theta_true,
        thetas,
        t,
        diverged_at,
        ident.verdict,
        pipeline,
        intervals,
        positions[: len(thetas)],
    )
