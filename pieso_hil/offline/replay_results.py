"""A replay's result folder: ``identified.yaml``, ``run.json`` and ``trajectory.csv``."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from pieso_hil.offline.replay import ReplayResult
from pieso_hil.runtime.documents import identified_document
from pieso_hil.runtime.results import new_run_dir, versions, write_json, write_yaml

__all__ = ["write_replay_results"]


def write_replay_results(
    result: ReplayResult,
    out_root: Path,
    true_parameters: tuple[float, ...] | None = None,
    run_dir: Path | None = None,
    sinks: dict[str, Any] | None = None,
) -> Path:
    """``identified.yaml``, ``run.json`` and ``trajectory.csv`` of a replay into ``run_dir``
    (default a new run folder); ``sinks``: the figures of its dashboard, for run.json."""
    config = result.config
    run_dir = run_dir or new_run_dir(out_root, f"{config.drive.name}-replay")
    regressor = result.pipeline.identification.observer.regressor
    identified = identified_document(
        config, result.pipeline.identification, regressor, true_parameters
    )
    write_yaml(run_dir / "identified.yaml", identified)
    counts = result.counts
    write_json(
        run_dir / "run.json",
        {
            "schema": 1,
            "drive": config.drive.name,
            "replay_of": str(result.source),
            "reason": "replayed",
            "samples": {k: v for k, v in vars(counts).items() if k != "errors"},
            "segments": [vars(segment) for segment in result.segments],
            "errors": counts.errors,
            "wall_s": result.wall_s,
            "samples_per_s": result.samples_per_s,
            "observer": config.observer.model_dump(mode="json"),
            "sinks": sinks or {},
            "versions": dict(versions()),
        },
    )
    names = list(result.pipeline.identification.observer.settings.parameter_names)
    with (run_dir / "trajectory.csv").open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(["t", *(f"theta_{n}" for n in names)])
        writer.writerows(
            [repr(float(t)), *map(repr, map(float, row))]
            for t, row in zip(result.t, result.theta_hat)
        )
    return run_dir
