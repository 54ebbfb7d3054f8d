"""Batch replay: many logs through ``pieso-hil replay FOLDER``, aggregate samples/s end to end.

Synthetic run folders (a candump ``can.log`` by :func:`bench.replay_throughput.write_log` and the
demo's ``config.yaml``) are replayed by the real command line in a fresh process, timed from its
start to its exit (imports, process pool, every result folder), once in one process
(``--jobs 1``) and once over the cores (``--jobs`` = cores); python-can's own ``can.LogReader``
reads the same files in the same run, so the ratio is against a figure of this machine today.
Where the time goes: cProfile of one 60 s log's :func:`pieso_hil.offline.batch.replay_one`.
Whether an :class:`~pieso_hil.core.bank.ObserverBank` stepping the logs in lockstep could help:
the observer step's share of that profile, and the bank's tick against single steps at the
batch's log count (:func:`bench.bank.tick_cpu_us`).
"""

from __future__ import annotations

import cProfile
import hashlib
import json
import os
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import can

from bench.bank import tick_cpu_us
from bench.replay_throughput import write_log

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "pme1r_demo.yaml"

#: cProfile rows: what each part of one log's replay is, and the functions whose cumulative time
#: it is (file suffix, function name)
PARTS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("python-can's candump parser", (("can/io/canutils.py", "__iter__"),)),
    (
        "driver: decode and checks (cantools)",
        (
            ("drivers/frame_link.py", "ingest"),
            ("drivers/frame_link.py", "input_value"),
            ("drivers/frame_link.py", "owns"),
            ("drivers/frame_link.py", "wire_value"),
            ("drivers/frame_link.py", "take_samples"),
        ),
    ),
    ("PIESO.step", (("pieso_hil/core/observer.py", "step"),)),
    ("confidence (interval evidence)", (("pieso_hil/core/confidence.py", "update"),)),
    ("excitation and convergence monitors", (("pieso_hil/core/identification.py", "update"),)),
    (
        "result files (validation, identified.yaml)",
        (("offline/replay_results.py", "write_replay_results"),),
    ),
)


def _write_run(folder: Path, seconds: float, seed: int) -> int:
    folder.mkdir(parents=True)
    shutil.copy(CONFIG, folder / "config.yaml")
    return write_log(folder / "can.log", seconds, seed)


def write_runs(root: Path, lengths: list[float]) -> int:
    """A run folder per length (s), written over the cores; the samples of all."""
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        futures = [
            pool.submit(_write_run, root / f"run-{i:02d}-{int(s)}s", s, i + 1)
            for i, s in enumerate(lengths)
        ]
        return sum(f.result() for f in futures)


def read_with_python_can(logs: list[Path]) -> dict[str, Any]:
    """python-can's LogReader over every file, in this process: frames and frames/s."""
    frames = 0
    began = time.perf_counter()
    for log in logs:
        for _ in can.LogReader(str(log)):
            frames += 1
    wall = time.perf_counter() - began
    return {"frames": frames, "wall_s": wall, "frames_per_s": frames / wall}


def replay_batch(root: Path, out: Path, jobs: int) -> dict[str, Any]:
    """``pieso-hil replay ROOT --jobs J`` in a fresh process, wall clock from start to exit."""
    began = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "pieso_hil", "replay", str(root), "--out", str(out)]
        + ["--jobs", str(jobs)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"batch replay failed ({done.returncode}): {done.stderr[-2000:]}")
    logs = []
    digest = hashlib.sha256()
    for run in sorted(
        out.iterdir(), key=lambda p: json.loads((p / "run.json").read_text())["replay_of"]
    ):
        document = json.loads((run / "run.json").read_text())
        logs.append(
            {
                "log": Path(document["replay_of"]).parent.name,
                "samples": document["samples"]["processed"],
                "replay_s": document["wall_s"],
                "samples_per_s": document["samples_per_s"],
            }
        )
        digest.update((run / "trajectory.csv").read_bytes())
    samples = sum(log["samples"] for log in logs)
    return {
        "jobs": jobs,
        "wall_s": wall,
        "samples": samples,
        "frames": 2 * samples,  # every sample: one feedback frame and one command frame
        "samples_per_s": samples / wall,
        "logs": logs,
        "summary": done.stdout.strip().splitlines()[-1],
        "trajectories_sha256": digest.hexdigest(),
    }


def profile_one(log: Path, out: Path) -> dict[str, Any]:
    """cProfile of one log's replay_one (after the imports): each part's share of its time."""
    from pieso_hil.offline.batch import BatchOptions, preload, replay_one

    preload()
    options = BatchOptions(out=out)
    replay_one(log, options)  # the first log of a process pays its first calls: not measured
    profiler = cProfile.Profile()
    profiler.enable()
    outcome = replay_one(log, options)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]  # the raw table
    total = max(row[3] for row in stats.values())
    shares: dict[str, float] = {}
    for part, functions in PARTS:
        shares[part] = (
            sum(
                row[3]
                for (path, _, name), row in stats.items()
                if any(path.endswith(suffix) and name == function for suffix, function in functions)
            )
            / total
        )
    shares["the rest (replay loop, pipeline, segments, python-can's Message)"] = 1.0 - sum(
        shares.values()
    )
    return {"samples": outcome.samples, "profiled_s": total, "shares": shares}


def main(
    long_logs: int = 2, long_s: float = 600.0, short_logs: int = 8, short_s: float = 60.0
) -> dict[str, Any]:
    cores = os.cpu_count() or 1
    lengths = [long_s] * long_logs + [short_s] * short_logs
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder) / "runs"
        root.mkdir()
        write_runs(root, lengths)
        logs = sorted(root.rglob("can.log"))
        load = os.getloadavg()  # the machine is shared: what else ran on its cores
        reader = read_with_python_can(logs)
        runs = [replay_batch(root, Path(folder) / f"out-{jobs}", jobs) for jobs in (1, cores)]
        short = next(log for log in logs if log.parent.name.endswith(f"-{int(short_s)}s"))
        profile = profile_one(short, Path(folder) / "profile")
    same = runs[0]["trajectories_sha256"] == runs[-1]["trajectories_sha256"]
    bank = tick_cpu_us(len(lengths), 600)
    best = runs[-1]
    figures = {
        "logs": len(lengths),
        "lengths_s": lengths,
        "cores": cores,
        "load_average_1_5_15_min": load,
        "python_can_reader": reader,
        "runs": runs,
        "samples_per_s": best["samples_per_s"],
        "frames_per_s": best["frames"] / best["wall_s"],
        "over_python_can": best["frames"] / best["wall_s"] / reader["frames_per_s"],
        # every sample is two frames: what the cores' reading alone would allow
        "reader_ceiling_samples_per_s": reader["frames_per_s"] * cores / 2,
        "pool_speedup": runs[0]["wall_s"] / best["wall_s"],
        "same_results_1_and_n_jobs": same,
        "profile": profile,
        "bank": bank,
    }
    print(
        f"Batch replay: {len(lengths)} candump logs ({long_logs} x {long_s:g} s, {short_logs} x {short_s:g} s, 100 Hz),"
        f" `pieso-hil replay FOLDER`, wall clock of the whole command incl. process start; {cores} cores"
        f" shared (load average before: {load[0]:.2f})"
    )
    print(
        f"  python-can LogReader alone, one process: {reader['frames_per_s']:9,.0f} frames/s"
        f" ({reader['frames']} frames in {reader['wall_s']:.2f} s); read on {cores} cores with"
        f" nothing else done, {figures['reader_ceiling_samples_per_s']:,.0f} samples/s"
        " (2 frames a sample): the ceiling of any replay through python-can's reader"
    )
    for run in runs:
        print(
            f"  --jobs {run['jobs']}: {run['samples_per_s']:9,.0f} samples/s aggregate"
            f" ({run['samples']} samples, {run['frames']} frames in {run['wall_s']:.2f} s;"
            f" {run['frames'] / run['wall_s'] / reader['frames_per_s']:.2f} x python-can's frames/s)"
        )
    rates = [log["samples_per_s"] for log in best["logs"]]
    print(
        f"  per log (replay loop, --jobs {best['jobs']}): {min(rates):,.0f} to {max(rates):,.0f} samples/s;"
        f" pool speed-up {figures['pool_speedup']:.2f}x; results equal across --jobs: {same}"
        f" (target 100,000 samples/s aggregate: {'met' if best['samples_per_s'] >= 100_000 else 'not met'})"
    )
    print(
        f"  where one {short_s:g} s log's time goes (cProfile, {profile['profiled_s']:.2f} s profiled):"
    )
    for part, share in profile["shares"].items():
        print(f"    {share:6.1%}  {part}")
    print(
        f"  an ObserverBank of {bank['axes']} axes: tick {bank['bank_tick_us']:.0f} us against"
        f" {bank['singles_tick_us']:.0f} us for {bank['axes']} single steps ({bank['singles_over_bank']:.2f}x)"
    )
    return figures
