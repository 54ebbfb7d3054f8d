"""Shared fixtures: the repository's paths and a runner for the real CLI as a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

# Fixed seeds and no wall-clock deadlines: this machine's timing is noisy.
settings.register_profile("pieso", derandomize=True, deadline=None, max_examples=200)
settings.load_profile("pieso")


def run_cli(*args: str, timeout: float = 300, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``python -m pieso_hil ARGS`` and capture its output."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, "-m", "pieso_hil", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd or REPO,
        env=env,
    )


@pytest.fixture
def cli():
    return run_cli


def demo_config(folder: Path, channel: str, tolerant: bool = True, protocol: str = "pme1r", **sections: dict) -> Path:
    """configs/pme1r_demo.yaml (``protocol`` "odrive": configs/odrive_can0.yaml, run to the end)
    with an in-process emulator on its own virtual channel, written into ``folder``.

    ``tolerant`` widens the two watchdogs (the service's feedback timeout to 20 ticks, the emulated
    drive's command timeout to 0.5 s): these tests share a 2-core machine with other processes and
    an emulator inside the service's own process, where frames can leave 100 ms late. The
    watchdogs themselves are tested with their defaults, on their own.
    """
    import yaml

    if protocol == "odrive":
        document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
        document["identification"]["stop_when_converged"] = False
    else:
        document = yaml.safe_load((CONFIGS / "pme1r_demo.yaml").read_text())
    document["bus"] = {"interface": "virtual", "channel": channel}
    emulator = yaml.safe_load((CONFIGS / "emulator" / f"{protocol}.yaml").read_text())
    if tolerant:
        document["safety"]["feedback_timeout_ticks"] = 20
        emulator["timing"]["watchdog_timeout"] = 0.5
    for name, values in sections.items():
        if name == "emulator_yaml":
            for key, value in values.items():
                emulator.setdefault(key, {}).update(value) if isinstance(value, dict) else emulator.__setitem__(key, value)
        elif isinstance(values, dict) and isinstance(document.get(name), dict):
            document[name].update(values)
        else:
            document[name] = values
    (folder / "emulator.yaml").write_text(yaml.safe_dump(emulator))
    document["emulator"] = {"config": str(folder / "emulator.yaml")}
    path = folder / "run.yaml"
    path.write_text(yaml.safe_dump(document))
    return path
