"""The service's own loop serving N drives (``drives:``), against a bare sleep loop beside it.

``pieso-hil run``'s :class:`~pieso_hil.runtime.service.Service` on ``configs/arm6_demo.yaml``'s
top level with N PME1R joints (up to 16 per bus: the PME1R's 4-bit node ids, so 32 are two
virtual buses), each joint emulated in the same process (one rig thread per bus): the figures
are run.json's loop statistics. The bare loop (a thread sleeping to the same absolute deadlines,
doing nothing) runs in the same process at the same time, so its late wake-ups are the machine's
own noise, under the same load.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pieso_hil.config import RunConfig
from pieso_hil.runtime.service import Service

ARM = Path(__file__).resolve().parents[1] / "configs" / "arm6_demo.yaml"
PER_BUS = 16  # PME1R node ids 0..15


def _config(drives: int, folder: Path) -> RunConfig:
    document = yaml.safe_load(ARM.read_text())
    emulator = yaml.safe_load(Path(document["emulator"]["config"]).read_text())
    emulator["timing"]["watchdog_timeout"] = 1.0  # a stall shows as missed deadlines, not a stop
    (folder / "emulator.yaml").write_text(yaml.safe_dump(emulator))
    document["emulator"]["config"] = str(folder / "emulator.yaml")
    document["safety"]["feedback_timeout_ticks"] = 100
    document["safety"]["first_feedback_timeout_s"] = 10.0  # 32 emulators start in this process
    document["sinks"] = {"status_line": "off"}
    document["results"] = {"dir": str(folder), "record_can": None, "record_trajectory": False}
    document["drives"] = [
        {
            "drive": {"name": f"j{i}", "node_id": i % PER_BUS},
            "bus": {"interface": "virtual", "channel": f"bench-several-{i // PER_BUS}"},
        }
        for i in range(drives)
    ]
    return RunConfig.model_validate(document)


class _BareLoop(threading.Thread):
    """Sleeps to absolute 10 ms deadlines and records how late each wake-up is."""

    def __init__(self, period_s: float) -> None:
        super().__init__(daemon=True)
        self.period_s = period_s
        self.lateness: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        deadline = time.monotonic()
        while not self.stop.is_set():
            deadline += self.period_s
            time.sleep(max(0.0, deadline - time.monotonic()))
            self.lateness.append(time.monotonic() - deadline)


def measure(drives: int, seconds: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as folder:
        config = _config(drives, Path(folder))
        bare = _BareLoop(1.0 / config.loop.rate_hz)
        bare.start()
        try:
            outcome = Service(config, duration_s=seconds).run()
        finally:
            bare.stop.set()
            bare.join(2.0)
    loop = outcome.run["loop"]
    late = np.asarray(bare.lateness)
    errors = [
        drive["parameters"]["b"]["value"] for drive in outcome.run["drives"].values()
    ]  # finite: every axis identified something
    return {
        "drives": drives,
        "seconds": seconds,
        "reason": outcome.reason,
        "ticks": loop["ticks"],
        "tick_cpu_p50_us": loop["tick_cpu_p50_us"],
        "tick_cpu_p99_us": loop["tick_cpu_p99_us"],
        "compute_p50_us": loop["compute_p50_us"],
        "overruns": loop["overruns"],
        "missed_deadlines": loop["missed_deadlines"],
        "bare_late_over_period": int(np.sum(late > 1.0 / config.loop.rate_hz)),
        "bare_lateness_p99_us": float(np.percentile(late, 99) * 1e6) if late.size else None,
        "axes_with_estimates": sum(np.isfinite(errors)),
    }


def main(drive_counts: tuple[int, ...] = (1, 4, 16, 32), seconds: float = 20.0) -> dict[str, Any]:
    print(
        f"Several drives in the service's loop: N PME1R joints emulated in-process, {seconds:g} s at 100 Hz"
    )
    rows = [measure(n, seconds) for n in drive_counts]
    one = rows[0]["tick_cpu_p50_us"]
    for row in rows:
        if row["tick_cpu_p50_us"] is None or one is None:
            print(f"  {row['drives']:>3} drives: no tick ran ({row['reason']})")
            continue
        print(
            f"  {row['drives']:>3} drives: tick CPU p50 {row['tick_cpu_p50_us']:6.0f} us"
            f" ({row['tick_cpu_p50_us'] / one:4.1f}x one), p99 {row['tick_cpu_p99_us']:6.0f} us |"
            f" overruns {row['overruns']:>4}, missed {row['missed_deadlines']:>3} of {row['ticks']}"
            f" | bare loop late by a period {row['bare_late_over_period']:>3} | {row['reason']}"
        )
    return {"rows": rows}
