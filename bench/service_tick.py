"""The 100 Hz service's own cost: full tick overhead and lateness against the in-process emulator."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import yaml

from pieso_hil.config import RunConfig, load_config
from pieso_hil.runtime.service import Service


def run_service(
    duration_s: float,
    rate_hz: float = 100.0,
    channel: str = "bench-tick",
    sinks: tuple[str, ...] = (),
) -> dict[str, Any]:
    """A demo run with the given sinks on (``rerun``: save; ``zenoh``: the loopback peer)."""
    from pieso_hil.sinks.rerun.config import RerunSinkConfig
    from pieso_hil.sinks.zenoh.config import ZenohSinkConfig

    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    sink_update: dict[str, Any] = {"status_line": "off"}
    if "rerun" in sinks:
        sink_update["rerun"] = RerunSinkConfig.from_cli(["save"], None)
    if "zenoh" in sinks:
        sink_update["zenoh"] = ZenohSinkConfig()
    with tempfile.TemporaryDirectory() as out:
        # a stall of this shared machine must show as missed deadlines, not end the measurement by
        # the demo's watchdogs (10 ticks here, 0.3 s in the drive): both widened to 1 s
        emulator = yaml.safe_load(Path(config.emulator.config).read_text())
        emulator["timing"]["watchdog_timeout"] = 1.0
        emulator_path = Path(out) / "emulator.yaml"
        emulator_path.write_text(yaml.safe_dump(emulator))
        config = config.model_copy(
            update={
                "bus": {**config.bus, "channel": channel},
                "loop": config.loop.model_copy(update={"rate_hz": rate_hz}),
                "sinks": config.sinks.model_copy(update=sink_update),
                "safety": config.safety.model_copy(update={"feedback_timeout_ticks": int(rate_hz)}),
                "emulator": config.emulator.model_copy(update={"config": str(emulator_path)}),
            }
        )
        outcome = Service(config, duration_s=duration_s, out_dir=Path(out)).run()
    return outcome.run["loop"] | {"reason": outcome.reason, "fault": outcome.run["fault"]}


def main(duration_s: float = 60.0) -> dict[str, Any]:
    print(
        f"Service tick at 100 Hz, {duration_s:g} s each (drain, decode, observer, excitation, encode, send,"
    )
    print("  sink hand-off; CAN log and trajectory recording always on; emulator in-process)")
    results: dict[str, Any] = {}
    for name, sinks in (
        ("no live sinks", ()),
        ("rerun save", ("rerun",)),
        ("every sink (rerun save, zenoh)", ("rerun", "zenoh")),
    ):
        loop = run_service(duration_s, sinks=sinks)
        results[name] = loop
        print(
            f"  {name:<31} tick CPU p50 {loop['tick_cpu_p50_us']:4.0f} us  p99 {loop['tick_cpu_p99_us']:5.0f} us | wall p50 {loop['compute_p50_us']:4.0f} us  p99 {loop['compute_p99_us']:6.0f} us | lateness p50 {loop['lateness_p50_us']:4.0f} us"
            f"  p99 {loop['lateness_p99_us']:6.0f} us | ticks {loop['ticks']} overruns {loop['overruns']} missed {loop['missed_deadlines']} ({loop['reason']})"
        )
    print(
        "  (target: tick p50 <= 200 us; the Rerun sink adds <= 50 us at the median. Wall time includes"
    )
    print(
        "   waiting for the GIL, held meanwhile by the emulator's physics thread in the same process)"
    )
    results["ticks"] = results["no live sinks"]["ticks"]
    return results
