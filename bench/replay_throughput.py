"""Replay throughput: a 10-minute 100 Hz PME1R log identified offline, samples per second."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.pme1r import PME1RCodec, PME1RStatus, wrapped
from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.excitation import Excitation, ExcitationSettings
from pieso_hil.offline.replay import replay_log
from sim.pme1r import PME1RPhysics


def write_log(path: Path, seconds: float, seed: int = 1) -> int:
    """A candump log of the emulator's physics as the drive and the host would put it on the bus."""
    codec = PME1RCodec(1)
    physics = PME1RPhysics(seed=seed)
    excitation = Excitation(
        ExcitationSettings(amplitude=0.5, seed=seed, position_window=(-50.0, 50.0))
    )
    samples = int(seconds * 100)
    with can.Logger(str(path)) as writer:
        for j in range(samples):
            position, velocity = physics.measure()
            position_wrapped = wrapped(position)
            status = int(PME1RStatus.ENABLED)
            feedback = codec.encode(
                "PME1R_Feedback",
                {
                    "Position": position_wrapped,
                    "Velocity": max(-327.0, min(327.0, velocity)),
                    "Counter": j % 256,
                    "Status": status,
                },
                strict=False,
            )
            feedback.timestamp = j * 0.01
            writer.on_message_received(feedback)
            u = excitation.next(j * 0.01, position, velocity)
            command = codec.command(u, j)
            command.timestamp, command.is_rx = j * 0.01 + 0.0005, False
            writer.on_message_received(command)
            physics.advance(u, 0.01)
    return samples


def main(seconds: float = 600.0, repeats: int = 3) -> dict[str, Any]:
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    rates: list[float] = []
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "can.log"
        write_log(path, seconds)
        for _ in range(repeats):
            result = replay_log(path, config)
            rates.append(result.samples_per_s)
    figures = {
        "samples": result.counts.processed,
        "repeats": repeats,
        "samples_per_s": float(np.median(rates)),
        "samples_per_s_min": min(rates),
        "samples_per_s_max": max(rates),
    }
    print(
        f"Replay of a {seconds / 60:g}-minute 100 Hz candump log (python-can reader, cantools decode, PIESO), {repeats} repeats"
    )
    print(
        f"  {figures['samples_per_s']:8.0f} samples/s median [{figures['samples_per_s_min']:.0f}, {figures['samples_per_s_max']:.0f}] ({figures['samples']} samples; target 100,000)"
    )
    return figures
