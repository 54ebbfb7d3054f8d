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
