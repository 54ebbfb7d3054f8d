"""The service's own loop serving N drives (``drives:``), with and without the observer bank,
against a bare sleep loop beside it.

``pieso-hil run``'s :class:`~pieso_hil.runtime.service.Service` with N drives in one loop, two rigs:

* ``process`` (the scale figures): N ODrive axes (CANSimple node ids 0..63, so 32 on one bus)
  emulated by one ``pieso-sim --drives N`` in a process of its own on a python-can-remote bus
  server (``bench/scale.py``'s rig), so the emulators' physics does not hold the loop's GIL, as on
  a real rig, where the drives are not on the host;
* ``in-process``: ``configs/arm6_demo.yaml``'s PME1R joints (16 per virtual bus: the PME1R's 4-bit
  node ids), emulated in the service's own process (one rig thread per bus), as the demo runs.

Each N runs twice, ``loop.observer_bank: off`` (N single observers) and ``on`` (the bank steps
every round where two or more axes have a sample). The figures are run.json's loop statistics:
tick CPU (the loop thread's own CPU time), the loop's CPU over the run per drive and sample
(a tick after a late one takes two samples a drive: its CPU is not one tick's), overruns and
missed deadlines; the bare loop (a thread
sleeping to the same absolute deadlines, doing nothing) runs in the same process at the same time,
so its late wake-ups are the machine's own noise under the same load.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bench import scale
from pieso_hil.config import RunConfig
from pieso_hil.runtime.service import Service

REPO = Path(__file__).resolve().parents[1]
ARM = REPO / "configs" / "arm6_demo.yaml"
ODRIVE = REPO / "configs" / "odrive_can0.yaml"
PER_BUS = 16  # PME1R node ids 0..15
MODES = ("off", "on")


def _in_process_config(drives: int, folder: Path, observer_bank: str) -> RunConfig:
    document = yaml.safe_load(ARM.read_text())
    emulator = yaml.safe_load(Path(document["emulator"]["config"]).read_text())
    emulator["timing"]["watchdog_timeout"] = 1.0  # a stall shows as missed deadlines, not a stop
    (folder / "emulator.yaml").write_text(yaml.safe_dump(emulator))
    document["emulator"]["config"] = str(folder / "emulator.yaml")
    document["drives"] = [
        {
            "drive": {"name": f"j{i}", "node_id": i % PER_BUS},
            "bus": {"interface": "virtual", "channel": f"bench-several-{i // PER_BUS}"},
        }
        for i in range(drives)
    ]
    return _common(document, folder, observer_bank)


def _process_config(address: str, drives: int, folder: Path, observer_bank: str) -> RunConfig:
    document = yaml.safe_load(ODRIVE.read_text())
    document["bus"] = {"interface": "remote", "channel": address}
    # 32 axes and their bus server share 2 cores with the loop: a drive may answer late at start
    document["drive"] |= {"name": "bench-odrives", "activate_timeout_s": 5.0}
    document["identification"]["stop_when_converged"] = False
    document["drives"] = [{"drive": {"name": f"axis-{i}", "node_id": i}} for i in range(drives)]
    return _common(document, folder, observer_bank)


def _common(document: dict[str, Any], folder: Path, observer_bank: str) -> RunConfig:
    document["safety"]["feedback_timeout_ticks"] = 100
    document["safety"]["first_feedback_timeout_s"] = 10.0  # 32 emulators start meanwhile
    document["sinks"] = {"status_line": "off"}
    document["results"] = {"dir": str(folder), "record_can": None, "record_trajectory": False}
    document["loop"] = {**document.get("loop", {}), "observer_bank": observer_bank}
    return RunConfig.model_validate(document)


class _BareLoop(threading.Thread):
    """Sleeps to absolute deadlines one period apart and records how late each wake-up is."""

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


def _processed(outcome: Any) -> int:
    """Samples the run's drives observed, all together."""
    return sum(drive["samples_processed"] for drive in outcome.run["drives"].values())


def _run(config: RunConfig, seconds: float) -> dict[str, Any]:
    bare = _BareLoop(1.0 / config.loop.rate_hz)
    bare.start()
    try:
        outcome = Service(config, duration_s=seconds).run()
    finally:
        bare.stop.set()
        bare.join(2.0)
    loop = outcome.run["loop"]
    late = np.asarray(bare.lateness)
    banks = loop["observer_bank"]["banks"]
    values = [drive["parameters"] for drive in outcome.run["drives"].values()]
    fault = outcome.run.get("fault")
    return {
        "reason": outcome.reason,
        "fault": None if fault is None else f"{fault['drive']}: {fault['message']}",
        "ticks": loop["ticks"],
        "ticks_run": loop["ticks_run"],
        "tick_cpu_p50_us": loop["tick_cpu_p50_us"],
        "tick_cpu_p99_us": loop["tick_cpu_p99_us"],
        # the loop's CPU per drive and sample: unlike a tick's, not raised by ticks that took two
        # samples after a late one
        "cpu_per_sample_us": (
            loop["tick_cpu_total_s"] / processed * 1e6
            if (processed := _processed(outcome))
            else None
        ),
        "compute_p50_us": loop["compute_p50_us"],
        "overruns": loop["overruns"],
        "missed_deadlines": loop["missed_deadlines"],
        "bare_late_over_period": int(np.sum(late > 1.0 / config.loop.rate_hz)),
        "bare_lateness_p99_us": float(np.percentile(late, 99) * 1e6) if late.size else None,
        "bank_rounds": sum(bank["rounds"] for bank in banks),
        "bank_steps": sum(bank["bank_steps"] for bank in banks),
        "axes_with_estimates": sum(
            all(np.isfinite(entry["value"]) for entry in parameters.values())
            for parameters in values
        ),
    }


def measure(drives: int, seconds: float, rig: str = "process") -> dict[str, Any]:
    """Both bank modes for ``drives`` axes on ``rig`` (``process`` or ``in-process``)."""
    row: dict[str, Any] = {"drives": drives, "seconds": seconds, "rig": rig}
    for mode in MODES:
        with tempfile.TemporaryDirectory() as name:
            folder = Path(name)
            if rig == "in-process":
                row[mode] = _run(_in_process_config(drives, folder, mode), seconds)
                continue
            final: dict[str, Any] = {}
            with scale.rig(drives, folder, final) as (address, _emulators, _server, _true):
                row[mode] = _run(_process_config(address, drives, folder, mode), seconds)
    return row


def _print(rows: list[dict[str, Any]]) -> None:
    one = {mode: rows[0][mode]["tick_cpu_p50_us"] for mode in MODES}
    print(
        "  drives | tick CPU p50, us: singles   bank  (singles/bank) | per axis, us: singles  bank |"
        " vs one drive: singles  bank | CPU per drive and sample, us: singles  bank |"
        " overruns, missed: singles   bank | bare loop late"
    )
    for row in rows:
        off, on = row["off"], row["on"]
        if off["tick_cpu_p50_us"] is None or on["tick_cpu_p50_us"] is None:
            print(f"  {row['drives']:>6} | no tick ran: {off['fault'] or off['reason']}")
            continue
        n = row["drives"]
        per = [
            (r["tick_cpu_p50_us"] - one[m]) / (n - 1) if n > 1 else r["tick_cpu_p50_us"]
            for m, r in (("off", off), ("on", on))
        ]
        print(
            f"  {n:>6} | {off['tick_cpu_p50_us']:>22.0f} {on['tick_cpu_p50_us']:>6.0f}"
            f"  ({off['tick_cpu_p50_us'] / on['tick_cpu_p50_us']:4.2f}x) |"
            f" {per[0]:>20.0f} {per[1]:>5.0f} |"
            f" {off['tick_cpu_p50_us'] / one['off']:>20.1f}x {on['tick_cpu_p50_us'] / one['on']:>4.1f}x |"
            f" {_us(off['cpu_per_sample_us']):>36} {_us(on['cpu_per_sample_us']):>5} |"
            f" {off['overruns']:>4}, {off['missed_deadlines']:>3}   {on['overruns']:>4}, {on['missed_deadlines']:>3}"
            f" of {on['ticks']} | {off['bare_late_over_period']:>3}, {on['bare_late_over_period']:>3}"
            f" | {off['reason']}, {on['reason']}; bank stepped {on['bank_steps']} of {on['bank_rounds']} rounds"
        )
        for mode, run in (("singles", off), ("bank", on)):
            if run["fault"] is not None:
                print(f"  {'':>6}   {mode}, fault: {run['fault'][:160]}")


def _us(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def main(
    drive_counts: tuple[int, ...] = (1, 4, 16, 32),
    seconds: float = 20.0,
    rigs: tuple[str, ...] = ("process", "in-process"),
) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for rig in rigs:
        print(
            f"Several drives in the service's loop ({rig} emulators), {seconds:g} s at 100 Hz,"
            " N single observers and the observer bank:"
        )
        rows = [measure(n, seconds, rig) for n in drive_counts]
        _print(rows)
        results[rig] = rows
    return results
