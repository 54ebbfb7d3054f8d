"""A replay's result folder: ``identified.yaml``, ``run.json`` and ``trajectory.csv``."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path
from typing import Any

from pieso_hil.offline.replay import ReplayResult
from pieso_hil.runtime.documents import config_sha256, identified_document
from pieso_hil.runtime.results import new_run_dir, versions, write_json, write_yaml, yaml_text

__all__ = ["write_replay_results"]


def write_replay_results(
    result: ReplayResult,
    out_root: Path,
    true_parameters: tuple[float, ...] | None = None,
    run_dir: Path | None = None,
    sinks: dict[str, Any] | None = None,
    out_named: str = "results.dir",
) -> Path:
    """``identified.yaml``, ``run.json`` and ``trajectory.csv`` of a replay into ``run_dir``
    (default a new run folder in ``out_root``, which ``out_named`` gave: ``--out`` or
    ``results.dir``); ``sinks``: the figures of its dashboard, for run.json."""
    config = result.config
    run_dir = run_dir or new_run_dir(out_root, f"{config.drive.name}-replay", out_named)
    regressor = result.pipeline.identification.observer.regressor
    identified = identified_document(
        config, result.pipeline.identification, regressor, true_parameters
    )
    text = yaml_text(identified)
    write_yaml(run_dir / "identified.yaml", identified)
    result.identified = identified
    counts = result.counts
    recorded = _recorded_run(result.source)
    given = recorded.get("identity")
    identity: dict[str, Any] = given if isinstance(given, dict) else {}
    write_json(
        run_dir / "run.json",
        {
            "schema": 1,
            "run_id": _replay_id(text, config_sha256(config)),
            "drive": config.drive.name,
            "protocol": config.drive.protocol,
            # the drive's identity as the replay's config names it (the registry's keys); what
            # the drive reported, the host and the times are the recorded run's, where known
            "identity": {
                "model": config.drive.model,
                "serial": config.drive.serial,
                "node_id": config.drive.node_id,
                "reported": identity.get("reported") or {},
            },
            "host": recorded.get("host"),
            "config_sha256": config_sha256(config),
            "started_utc": recorded.get("started_utc"),
            "ended_utc": recorded.get("ended_utc"),
            "replay_of": str(result.source),
            "replay_of_run_id": recorded.get("run_id"),
            "reason": "replayed",
            "samples": {
                k: v
                for k, v in vars(counts).items()
                if k not in ("errors", "clock_steps", "counter_restarts", "lost_by")
            },
            "lost_samples_by": counts.lost_by,
            "segments": [vars(segment) for segment in result.segments],
            "errors": counts.errors,
            "clock_steps": counts.clock_steps,
            "counter_restarts": counts.counter_restarts,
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
        # Python floats (tolist): their repr is numpy's, without a conversion per value
        writer.writerows(
            [repr(t), *map(repr, row)]
            for t, row in zip(result.t.tolist(), result.theta_hat.tolist())
        )
    return run_dir


def _recorded_run(log: Path) -> dict[str, Any]:
    """The run.json beside a recorded log (the run that recorded it), {} if none is readable."""
    try:
        document = json.loads((log.parent / "run.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    return document if isinstance(document, dict) else {}


def _replay_id(identified_text: str, config_hash: str) -> str:
    """The replay's run id: a digest of what was identified and of the config it was identified
    with (``config_sha256``: the drive's model and serial are in it, not in identified.yaml), a
    function of the log, the config and the window alone (neither holds a time of its own), so the
    same log replayed the same way is one record in the registry, not one a replay, and a replay
    with another config another; the log is not read a second time."""
    digest = hashlib.sha256(f"{config_hash}\n{identified_text}".encode())
    return "replay:" + digest.hexdigest()[:32]
