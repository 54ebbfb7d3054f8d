"""Shared fixtures: the repository's paths, a runner for the real CLI as a subprocess, and the lane
that runs the long real-time runs beside the rest of the suite."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


# --- the long-run lane --------------------------------------------------------------------------
# A few end-to-end runs take 20-60 s of wall time each, asleep most of it (about a tenth of a core:
# the loop's work is a few hundred us every 10 ms). Run in turn they were half the suite. A test
# marked ``@long_run(job)`` has its ``job(folder)`` run on one background thread from the session's
# start, one job after another, while the rest of the suite runs; the marked tests themselves run
# last and assert on what their job returned (``long_run_result``). One job at a time, so the lane
# adds at most one run's load to the tests beside it.

LongRunJob = Callable[[Path], Any]  # job(folder) -> what the test checks; may raise


def long_run(job: LongRunJob) -> pytest.MarkDecorator:
    """Mark a test whose long run ``job`` starts in the lane when the session does."""
    return pytest.mark.long_run.with_args(job)  # with_args: a lone callable would be taken as the test


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "long_run(job): the test's long run starts in the background lane with the session (tests/conftest.py)")


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.get_closest_marker("long_run") is not None)  # stable: marked ones last, in order


@dataclass
class _LaneJob:
    job: LongRunJob
    folder: Path
    done: threading.Event = field(default_factory=threading.Event)
    value: Any = None
    error: BaseException | None = None


class _LongRunLane:
    """The selected tests' jobs, run in collection order on one daemon thread."""

    def __init__(self, jobs: dict[str, _LaneJob]) -> None:
        self.jobs = jobs
        self._cancelled = threading.Event()
        self._thread = threading.Thread(target=self._run, name="long-run-lane", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for lane_job in self.jobs.values():
            if not self._cancelled.is_set():
                try:
                    lane_job.value = lane_job.job(lane_job.folder)
                except BaseException as error:  # noqa: BLE001 - handed to the test that owns the job
                    lane_job.error = error
            lane_job.done.set()

    def result(self, nodeid: str, timeout: float) -> Any:
        lane_job = self.jobs[nodeid]
        if not lane_job.done.wait(timeout):
            raise AssertionError(f"the long run of {nodeid} did not end within {timeout:g} s of this test's start")
        if lane_job.error is not None:
            raise lane_job.error
        return lane_job.value

    def close(self) -> None:
        """Start no further job and wait for the current one (its own timeout bounds it)."""
        self._cancelled.set()
        self._thread.join()


@pytest.fixture(scope="session", autouse=True)
def _long_run_lane(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[_LongRunLane]:
    jobs = {}
    for item in request.session.items:
        marker = item.get_closest_marker("long_run")
        if marker is not None:
            jobs[item.nodeid] = _LaneJob(marker.args[0], tmp_path_factory.mktemp(item.name[:40]))
    lane = _LongRunLane(jobs)
    yield lane
    lane.close()


@pytest.fixture
def long_run_result(request: pytest.FixtureRequest, _long_run_lane: _LongRunLane) -> Any:
    """What this test's ``@long_run`` job returned (its exception, if it raised)."""
    if request.node.get_closest_marker("long_run") is None:
        raise pytest.UsageError(f"{request.node.nodeid} uses long_run_result without @long_run(job)")
    return _long_run_lane.result(request.node.nodeid, timeout=280)  # within pytest-timeout's 300 s, to say which
