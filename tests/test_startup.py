"""Bringing drives up (``pieso_hil.runtime.startup``) on the emulator's virtual bus: a fault the
drive reports before its enable is the enable's refusal of that drive, whenever its frame arrives."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from drivers.pme1r import PME1RDrive, PME1RRequest
from pieso_hil.runtime.axis import SampleCounts
from pieso_hil.runtime.safety import SafetyMonitor, SafetySettings
from pieso_hil.runtime.startup import activate, wait_first_feedback
from tests.conftest import REPO, demo_config, long_run
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel, wait_until

#: s, every wait that is not the subject of its test: a loaded machine stalls for seconds
WAIT = 30.0


def _axis(name: str, drive: PME1RDrive) -> SimpleNamespace:
    """What the start-up reads of an axis: its name, drive, counts and safety monitor."""
    counts = SampleCounts()

    def count(result: object) -> None:
        counts.new += result.new_samples  # type: ignore[attr-defined]

    safety = SafetyMonitor(
        SafetySettings(max_command=1.0, feedback_timeout_ticks=10, loop_period_s=0.01)
    )
    return SimpleNamespace(name=name, drive=drive, counts=counts, count=count, safety=safety)


def test_a_fault_seen_before_the_first_feedback_is_the_enable_s_refusal_of_that_drive() -> None:
    """Before, a fault frame that came before the drive's first feedback ended the whole run as
    ``drive_fault`` (even with ``stop_axis``); one that came after was the enable's refusal of
    that drive. Which frame a loaded machine delivers first must not decide."""
    healthy_channel, faulted_channel = unique_channel(), unique_channel()
    with (
        emulator_on(healthy_channel) as healthy,
        emulator_on(faulted_channel) as faulted,
        sniffer(faulted_channel) as faulted_bus,
    ):
        faulted.set_fault("drive_fault", 1.0)
        drives = [
            PME1RDrive(
                {"interface": "virtual", "channel": channel}, node_id=1, activate_timeout=WAIT
            )
            for channel in (healthy_channel, faulted_channel)
        ]
        try:
            for drive in drives:
                drive.configure()
            # the faulted drive's heartbeat has been read before the wait begins
            wait_until(lambda: drives[1].read().drive_fault, WAIT, what="the fault's heartbeat")
            axes = [_axis("j1", drives[0]), _axis("j2", drives[1])]
            firsts = wait_first_feedback(axes, WAIT, 0.0025, lambda: False)
            assert firsts is not None and len(firsts) == 2
            assert all(axis.safety.fault is None for axis in axes)

            refused = activate(axes, keep_going=True)
            assert [refusal.axis for refusal in refused] == ["j2"]
            assert str(refused[0]).startswith("j2: activate: drive did not enable: drive reports")
            assert "0x4" in str(refused[0]) and "clear-faults" in str(refused[0])
            assert healthy.stats.enabled and not faulted.stats.enabled
            enable = drives[1].codec.request(PME1RRequest.ENABLE)
            sent = [(frame.arbitration_id, bytes(frame.data)) for frame in drain(faulted_bus)]
            assert (enable.arbitration_id, bytes(enable.data)) not in sent  # refused before asking
        finally:
            for drive in drives:
                drive.close()


# -- nothing imported while the loop runs -----------------------------------------------------

#: runs a service in a fresh interpreter and prints what it imported between the loop's start and
#: end, and the periodic identified.yaml's model check and intervals as the loop ended
_IMPORTS_DURING_THE_LOOP = """
import json, sys
from pathlib import Path
import yaml
from pieso_hil.config import RunConfig, load_config
from pieso_hil.runtime import loop
from pieso_hil.runtime.service import Service

seen = {}
original = loop.ControlLoop.run

def run(self, duration_s):
    seen["start"] = set(sys.modules)
    try:
        return original(self, duration_s)
    finally:
        seen["end"] = set(sys.modules)
        identified = yaml.safe_load((service.run_dir / "identified.yaml").read_text())
        seen["model_check"] = (identified.get("model_check") or {}).get("verdict")
        seen["fitted"] = identified["confidence"]["fitted"]

loop.ControlLoop.run = run
service = Service(load_config(Path(sys.argv[1]), RunConfig), duration_s=float(sys.argv[2]))
outcome = service.run()
print(json.dumps({
    "reason": outcome.reason,
    "imported": sorted(seen["end"] - seen["start"]),
    "model_check": seen["model_check"],
    "fitted": seen["fitted"],
}))
"""


def _imports_during_the_loop(folder: Path) -> dict[str, Any]:
    config = demo_config(
        folder,
        unique_channel(),
        long_run_lane=True,
        results={"dir": str(folder / "runs"), "periodic_s": 0.5},
        sinks={"status_line": "off"},
    )
    # 14.5 s: the model check filters (its scipy.signal) once it has 13 s of samples
    done = subprocess.run(
        [sys.executable, "-c", _IMPORTS_DURING_THE_LOOP, str(config), "14.5"],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@long_run(_imports_during_the_loop)
def test_a_run_imports_nothing_while_its_loop_runs(long_run_result: dict[str, Any]) -> None:
    """An import holds the interpreter: scipy.signal's, made by the results writer the first time
    the model check had its 10 s of samples, kept the loop's ticks waiting for about a second.
    A fresh interpreter's run imports every such module before its drives are enabled."""
    assert long_run_result["reason"] == "completed"
    # the paths that import late ran inside the loop: the model check judged, an interval fitted
    assert long_run_result["model_check"] not in (None, "not enough data")
    assert long_run_result["fitted"] is True
    assert long_run_result["imported"] == []
