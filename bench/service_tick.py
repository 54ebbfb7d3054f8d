"""The 100 Hz service's own cost: full tick overhead and lateness against the in-process emulator."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from pieso_hil.config import RunConfig, load_config
from pieso_hil.service import Service


def run_service(duration_s: float, rate_hz: float = 100.0, channel: str = "bench-tick") -> dict[str, Any]:
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    config = config.model_copy(
        update={
            "bus": {**config.bus, "channel": channel},
            "loop": config.loop.model_copy(update={"rate_hz": rate_hz}),
            "sinks": config.sinks.model_copy(update={"status_line": "off"}),
        }
    )
    with tempfile.TemporaryDirectory() as out:
        outcome = Service(config, duration_s=duration_s, out_dir=Path(out)).run()
    return outcome.run["loop"] | {"reason": outcome.reason}


def main(duration_s: float = 60.0) -> dict[str, Any]:
    loop = run_service(duration_s)
    print(f"Service tick at 100 Hz for {duration_s:g} s (drain, decode, observer, excitation, encode, send; emulator in-process)")
    print(f"  tick compute   p50 {loop['compute_p50_us']:7.0f} us   p99 {loop['compute_p99_us']:7.0f} us   (target: p50 <= 200 us)")
    print(f"  wake lateness  p50 {loop['lateness_p50_us']:7.0f} us   p99 {loop['lateness_p99_us']:7.0f} us")
    print(f"  ticks {loop['ticks']}, overruns {loop['overruns']}, missed deadlines {loop['missed_deadlines']} ({loop['reason']})")
    return loop
