"""Each interval's input under lost samples: the pipeline's pairing of samples with commands.

Offline (:func:`pieso_hil.offline.emulated.identify_offline`, the stiff link: in the model class,
so what is left is the pairing's): a share of the samples lost on the way, each lost tick sending
its command again and the next sample ending two periods, as the live loop does.

* with the feedback ``L`` periods late and ``observer.input_delay_ticks: L``: the window's fit
  against the truth, with and without the losses;
* each command reaching the physics 0.3 ms after its sample: the fit's move when the host is not
  told that latency (not told less told), with and without the losses, beside the latency term
  scaled to 0.3 ms (docs/confidence.md, "The latency term").

Not part of ``make bench`` (about 30 s): ``tools/isolated .venv/bin/python -m bench.pairing``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.confidence import LINKS
from pieso_hil.config import RunConfig, load_config
from pieso_hil.offline.emulated import identify_offline
from sim.config import load_emulator_config
from sim.nonideal import NonIdealConfig

DEMO = "configs/pme1r_demo.yaml"
LATENCY_S = 3e-4


def _config(delay_ticks: int = 0, unseen_latency_s: float | None = None) -> RunConfig:
    config = load_config(DEMO, RunConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"input_delay_ticks": delay_ticks})}
    )
    if unseen_latency_s is not None:
        identification = config.identification.model_copy(
            update={"unseen_latency_s": unseen_latency_s}
        )
        config = config.model_copy(update={"identification": identification})
    return config


def _plant(config: RunConfig) -> Any:
    return load_emulator_config(config.emulator.config).plant.model_copy(update=LINKS["stiff"])


def input_delay_with_losses(
    delays: tuple[int, ...] = (0, 1, 2),
    loss: float = 0.1,
    seeds: tuple[int, ...] = (1, 2, 3, 4),
    duration_s: float = 30.0,
) -> list[dict[str, Any]]:
    """The window's fit (% of the truth, b, d, q) per seed, with ``loss`` and without."""
    rows = []
    for delay in delays:
        config = _config(delay)
        plant = _plant(config)
        for share in (0.0, loss):
            errors = []
            for seed in seeds:
                run = identify_offline(
                    config,
                    plant,
                    duration_s,
                    seed=seed,
                    nonideal=NonIdealConfig(delay_ticks=delay),
                    sample_loss=share,
                )
                assert run.intervals is not None
                fit = np.asarray(run.intervals.theta_ls)
                errors.append((fit - run.theta_true) / np.abs(run.theta_true) * 100)
            table = np.array(errors)
            rows.append(
                {
                    "delay_ticks": delay,
                    "loss": share,
                    "error_percent": table.tolist(),
                    "mean_abs_b_percent": float(np.abs(table[:, 0]).mean()),
                }
            )
    return rows


def latency_move_with_losses(
    loss: float = 0.2, seeds: tuple[int, ...] = (1, 2, 3), duration_s: float = 90.0
) -> list[dict[str, Any]]:
    """Per seed, with ``loss`` and without: the fit's move by an untold 0.3 ms command latency and
    the latency term scaled to it (both % of the truth, b, d, q)."""
    config = _config(unseen_latency_s=LATENCY_S)
    plant = _plant(config)
    rows = []
    for share in (0.0, loss):
        for seed in seeds:
            runs = [
                identify_offline(
                    config,
                    plant,
                    duration_s,
                    seed=seed,
                    command_latency_s=LATENCY_S,
                    latency_seen=told,
                    sample_loss=share,
                )
                for told in (False, True)
            ]
            untold, told = (run.intervals for run in runs)
            assert untold is not None and told is not None and untold.latency is not None
            scale = np.abs(runs[0].theta_true) / 100
            rows.append(
                {
                    "loss": share,
                    "seed": seed,
                    "move_percent": ((untold.theta_ls - told.theta_ls) / scale).tolist(),
                    "term_percent": (untold.latency / scale).tolist(),
                }
            )
    return rows


def main() -> dict[str, Any]:
    delays = input_delay_with_losses()
    moves = latency_move_with_losses()
    print("Input delay configured, lost samples (stiff link, 30 s, seeds 1 to 4): fit error, %")
    for row in delays:
        cells = "  ".join(
            "[" + ", ".join(f"{v:+.3f}" for v in seed) + "]" for seed in row["error_percent"]
        )
        print(
            f"  delay {row['delay_ticks']}, loss {row['loss']:.0%}: mean |b| "
            f"{row['mean_abs_b_percent']:.3f}  b, d, q per seed {cells}"
        )
    print("An untold 0.3 ms command latency (90 s, seeds 1 to 3): the fit's move and the term, %")
    for row in moves:
        move = ", ".join(f"{v:+.4f}" for v in row["move_percent"])
        term = ", ".join(f"{v:.4f}" for v in row["term_percent"])
        print(f"  loss {row['loss']:.0%}, seed {row['seed']}: move b, d, q {move}; term {term}")
    return {"input_delay_with_losses": delays, "latency_move_with_losses": moves}


if __name__ == "__main__":
    main()
