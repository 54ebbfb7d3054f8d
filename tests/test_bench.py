"""The benchmark harness runs end to end on a tiny size, so it cannot rot (figures not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO


@pytest.mark.slow
def test_bench_quick_writes_every_part(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    done = subprocess.run(
        [sys.executable, "-m", "bench", "--quick", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads(out.read_text())
    assert {
        "machine",
        "versions",
        "observer_step",
        "paper",
        "peers",
        "service_tick",
        "replay",
        "batch_replay",
        "timing",
        "memory",
        "scale",
        "bank",
        "axis_frames",
        "tick_phases",
    } <= set(results)
    frames = results["axis_frames"]
    assert frames["shared_bus_read"]["one_drain"]["min_us"] > 0
    assert frames["decode_feedback"]["codec"]["min_us"] > 0
    assert results["service_tick"]["ticks"] > 0 and results["replay"]["samples"] > 0
    assert results["peers"]["flexible"]["pieso_default"]["divergences"] == 0
    assert [run["drives"] for run in results["scale"]["runs"]] == [1, 2]
    assert [run["axes"] for run in results["bank"]["runs"]] == [1, 4]
    phases = results["tick_phases"]["rows"]
    assert [row["drives"] for row in phases] == [1, 2]
    assert all(row["parts"]["Axis.drain"]["calls_per_tick"] > 0 for row in phases)
    floor = results["tick_phases"]["python_can_per_drive"]
    assert floor["send_us"] > 0 and floor["receive_us"] > 0
    batch = results["batch_replay"]
    assert batch["same_results_1_and_n_jobs"] and batch["runs"][-1]["samples"] == 1600
    assert batch["reader_ceiling_samples_per_s"] > batch["samples_per_s"]
    assert all(run["batches"] == 2 and run["bank_tick_us"] > 0 for run in results["bank"]["runs"])
    assert all(
        run["ticks"] == 100 and run["samples_per_axis_per_s"] > 0
        for run in results["scale"]["runs"]
    )
