"""Memory of a long run: the service's resident set size sampled while it runs (must stay flat)."""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path
from typing import Any

from pieso_hil.config import RunConfig, load_config
from pieso_hil.runtime.service import Service


def _rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def main(seconds: float = 600.0) -> dict[str, Any]:
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    config = config.model_copy(
        update={
            "bus": {**config.bus, "channel": "bench-memory"},
            "sinks": config.sinks.model_copy(update={"status_line": "off"}),
        }
    )
    samples: list[tuple[float, int]] = []
    stop = threading.Event()

    def sample() -> None:
        elapsed = 0.0
        while not stop.wait(5.0):
            elapsed += 5.0
            samples.append((elapsed, _rss_kib()))

    sampler = threading.Thread(target=sample, daemon=True)
    with tempfile.TemporaryDirectory() as out:
        sampler.start()
        outcome = Service(config, duration_s=seconds, out_dir=Path(out)).run()
        stop.set()
        sampler.join()
    # growth after the first minute (imports, caches and the recordings' buffers are warm by then)
    warm = [rss for t, rss in samples if t >= min(60.0, seconds / 2)]
    growth = (warm[-1] - warm[0]) if len(warm) >= 2 else 0
    figures = {
        "seconds": seconds,
        "rss_start_kib": samples[0][1] if samples else None,
        "rss_end_kib": samples[-1][1] if samples else None,
        "growth_after_warm_up_kib": growth,
        "reason": outcome.reason,
        "fault": None if outcome.fault is None else outcome.fault.as_dict(),
    }
    print(
        f"Memory over a {seconds:g} s run (RSS every 5 s): {figures['rss_start_kib']} KiB -> {figures['rss_end_kib']} KiB; "
        f"growth after warm-up {growth} KiB ({outcome.reason}{': ' + outcome.fault.message if outcome.fault else ''})"
    )
    return figures
