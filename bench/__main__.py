"""``python -m bench``: run every benchmark, print its figures, write bench/results.json.

``python -m bench --quick`` runs every part on a tiny size (the test suite does, so it cannot rot).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from pieso_hil.runtime.results import versions, write_json

from . import (
    axis_frames,
    bank,
    batch_replay,
    confidence,
    observer_cost,
    paper,
    peers,
    real_drives,
    replay_throughput,
    timing,
)

RESULTS = Path(__file__).with_name("results.json")


def _isolated(module: str, **kwargs: Any) -> Any:
    """Run ``bench.<module>.main(**kwargs)`` in a fresh interpreter: the service's timing and memory
    are measured without the heap and threads the other parts leave behind."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "figures.json"
        code = (
            "import json, sys; from bench import " + module + " as part; "
            f"json.dump(part.main(**{kwargs!r}), open({str(out)!r}, 'w'), default=str)"
        )
        subprocess.run(
            [sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1]
        )
        return json.loads(out.read_text())


def machine() -> dict[str, Any]:
    cpu = ""
    try:
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    import os

    return {
        "node": platform.node(),
        "machine": platform.machine(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m bench")
    parser.add_argument(
        "--quick", action="store_true", help="every part on a tiny size (seconds, not minutes)"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="where the figures go (JSON)")
    args = parser.parse_args(argv)
    quick = args.quick
    info = machine()
    print(
        f"machine: {info['node']} · {info['machine']} · {info['cpu']} · {info['cores']} cores · CPython {info['python']}"
    )
    results: dict[str, Any] = {
        "machine": info,
        "versions": dict(versions()),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "quick": quick,
    }
    results["observer_step"] = observer_cost.main(batches=5 if quick else 200)
    results["bank"] = bank.main(
        axis_counts=(1, 4) if quick else (1, 4, 16, 32), ticks=200 if quick else 6000
    )
    results["axis_frames"] = axis_frames.main(batches=2 if quick else 30)
    results["paper"] = paper.main(quick=quick)
    results["peers"] = peers.main(seeds=1 if quick else 8, seconds=5.0 if quick else 120.0)
    results["real_drives"] = real_drives.main(
        seeds=1 if quick else 8,
        rate_seeds=1 if quick else 20,
        seconds=10.0 if quick else 60.0,
        amplitude_seconds=10.0 if quick else 180.0,
    )
    seeds, seconds = (1, 25.0) if quick else (50, 60.0)
    results["confidence"] = confidence.main(seeds=seeds, seconds=seconds)
    results["service_tick"] = _isolated("service_tick", duration_s=2.0 if quick else 60.0)
    results["replay"] = replay_throughput.main(
        seconds=5.0 if quick else 600.0, repeats=1 if quick else 3
    )
    results["batch_replay"] = (
        batch_replay.main(long_logs=1, long_s=10.0, short_logs=2, short_s=3.0)
        if quick
        else batch_replay.main(long_logs=2, long_s=600.0, short_logs=8, short_s=60.0)
    )
    results["timing"] = timing.main(seconds=0.5 if quick else 60.0)
    results["memory"] = _isolated("memory", seconds=10.0 if quick else 600.0)
    results["scale"] = _isolated(
        "scale", drive_counts=(1, 2) if quick else (1, 4, 16, 32), seconds=1.0 if quick else 30.0
    )
    results["several_drives"] = _isolated(
        "several_drives",
        drive_counts=(1, 2) if quick else (1, 4, 16, 32),
        seconds=1.0 if quick else 20.0,
    )
    results["tick_phases"] = _isolated(
        "tick_phases", drive_counts=(1, 2) if quick else (1, 16), seconds=1.0 if quick else 10.0
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, results)  # non-finite figures (a diverged run) as null
    print(f"figures: {args.out}")
    return results


if __name__ == "__main__":
    main()
