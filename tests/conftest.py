"""Shared fixtures: the repository's paths, a runner for the real CLI as a subprocess, and the lane
that runs the long real-time runs beside the rest of the suite."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

# Fixed seeds and no wall-clock deadlines: this machine's timing is noisy.
settings.register_profile("pieso", derandomize=True, deadline=None, max_examples=200)
settings.load_profile("pieso")


def run_cli(
    *args: str, timeout: float = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess[str]:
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


LONG_RUN_WATCHDOG_S = 2.0  # s: both watchdogs of a long-run lane job (see demo_config)


def demo_config(
    folder: Path,
    channel: str,
    tolerant: bool = True,
    protocol: str = "pme1r",
    long_run_lane: bool = False,
    **sections: dict,
) -> Path:
    """configs/pme1r_demo.yaml (``protocol`` "odrive": configs/odrive_can0.yaml, run to the end;
    "cia402": configs/cia402_demo.yaml)
    with an in-process emulator on its own virtual channel, written into ``folder``.

    ``tolerant`` widens the two watchdogs (the service's feedback timeout to 20 ticks, the emulated
    drive's command timeout to 0.5 s): these tests share a 2-core machine with other processes and
    an emulator inside the service's own process, where frames can leave 100 ms late. The
    watchdogs themselves are tested with their defaults, on their own. ``long_run_lane``: a job of
    the long-run lane runs beside the rest of the suite, the browser test's software rendering
    included, which holds both cores for hundreds of ms (CI's stop 24: the demo run's emulator
    thread silent 201 ms): both watchdogs get :data:`LONG_RUN_WATCHDOG_S`.
    """
    import yaml

    if protocol == "odrive":
        document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
        document["identification"]["stop_when_converged"] = False
    elif protocol == "cia402":
        document = yaml.safe_load((CONFIGS / "cia402_demo.yaml").read_text())
        if tolerant:  # the drive's heartbeat: the emulator shares this process (and the machine)
            document["drive"]["cia402"]["heartbeat_timeout_s"] = 2.0
    else:
        document = yaml.safe_load((CONFIGS / "pme1r_demo.yaml").read_text())
    document["bus"] = {"interface": "virtual", "channel": channel}
    emulator = yaml.safe_load((CONFIGS / "emulator" / f"{protocol}.yaml").read_text())
    if long_run_lane:
        from pieso_hil.config import LoopConfig

        rate_hz = document.get("loop", {}).get("rate_hz", LoopConfig().rate_hz)
        document["safety"]["feedback_timeout_ticks"] = round(LONG_RUN_WATCHDOG_S * rate_hz)
        emulator["timing"]["watchdog_timeout"] = LONG_RUN_WATCHDOG_S
    elif tolerant:
        document["safety"]["feedback_timeout_ticks"] = 20
        emulator["timing"]["watchdog_timeout"] = 0.5
    for name, values in sections.items():
        if name == "emulator_yaml":
            for key, value in values.items():
                emulator.setdefault(key, {}).update(value) if isinstance(
                    value, dict
                ) else emulator.__setitem__(key, value)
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
    return pytest.mark.long_run.with_args(
        job
    )  # with_args: a lone callable would be taken as the test


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "long_run(job): the test's long run starts in the background lane with the session (tests/conftest.py)",
    )


def pytest_collection_modifyitems(
    session: pytest.Session, config: pytest.Config, items: list[pytest.Item]
) -> None:
    items.sort(
        key=lambda item: item.get_closest_marker("long_run") is not None
    )  # stable: marked ones last, in order


#: the lane's fixtures (:func:`lane_fixture`): fixture name -> job
_LANE_FIXTURES: dict[str, LongRunJob] = {}


def lane_fixture(name: str, job: LongRunJob) -> Any:
    """A session fixture ``name`` whose value is what ``job(folder)`` returned, run in the lane:
    a long run that several tests read (assign it to ``name`` in their module)."""
    _LANE_FIXTURES[name] = job

    def fixture(_long_run_lane: dict[str, Any]) -> Any:
        return _lane_result(_long_run_lane[f"fixture {name}"], f"the fixture {name}")

    return pytest.fixture(scope="session", name=name)(fixture)


def _xdist_worker() -> tuple[int, int]:
    """(this worker's index, the number of workers): (0, 1) in a session without pytest-xdist."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")  # gw0, gw1, ... (pytest-xdist's own names)
    if worker is None:
        return 0, 1
    return int(worker.removeprefix("gw")), int(os.environ["PYTEST_XDIST_WORKER_COUNT"])


class _HandedOver:
    """A lane job another pytest-xdist worker runs: its outcome, read from the file that worker
    writes when the job has ended (every worker collects the same items, so they agree whose
    job is whose; the tests that read it run wherever the scheduler sends them)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def result(self, timeout: float) -> Any:
        give_up = time.monotonic() + timeout
        while not self.path.exists():  # written whole by os.replace: there or not
            if time.monotonic() > give_up:
                raise FutureTimeout
            time.sleep(0.05)
        raised, outcome = pickle.loads(self.path.read_bytes())
        if raised:
            raise AssertionError(f"the long run raised on the worker that ran it:\n{outcome}")
        return outcome


def _handing_over(job: LongRunJob, path: Path) -> LongRunJob:
    """``job``, its outcome also written to ``path`` for the other workers (a traceback's text
    for an exception: not every exception survives pickling)."""

    def run(folder: Path) -> Any:
        try:
            value = job(folder)
        except BaseException:
            outcome: tuple[bool, Any] = (True, traceback.format_exc())
            raise
        else:
            outcome = (False, value)
            return value
        finally:
            partial = path.with_suffix(".partial")
            partial.write_bytes(pickle.dumps(outcome))
            os.replace(partial, path)

    return run


@pytest.fixture(scope="session", autouse=True)
def _long_run_lane(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, Any]]:
    """The lane's jobs on one worker thread: first those of the lane fixtures that selected tests
    use (those tests run mid-session), then the selected ``@long_run`` tests', in collection order.
    Under pytest-xdist each worker's lane runs every n-th job and hands its outcomes over."""
    items = request.session.items
    jobs: list[tuple[str, LongRunJob, str]] = [
        (f"fixture {name}", job, name[:40])
        for name, job in _LANE_FIXTURES.items()
        if any(name in getattr(item, "fixturenames", ()) for item in items)
    ]
    jobs += [
        (item.nodeid, marker.args[0], item.name[:40])
        for item in items
        if (marker := item.get_closest_marker("long_run")) is not None
    ]
    index, workers = _xdist_worker()
    # the workers' base folders are popen-gw0, popen-gw1, ... in one folder of this session
    handover = tmp_path_factory.getbasetemp().parent / "long-run-lane"
    if workers > 1:
        handover.mkdir(exist_ok=True)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="long-run-lane") as lane:
        results: dict[str, Any] = {}
        for number, (key, job, folder) in enumerate(jobs):
            path = handover / f"{number}.pickle"
            if number % workers != index:
                results[key] = _HandedOver(path)
                continue
            run = _handing_over(job, path) if workers > 1 else job
            results[key] = lane.submit(run, tmp_path_factory.mktemp(folder))
        yield results
        lane.shutdown(cancel_futures=True)  # a session that ends early starts no further job


def _lane_result(future: Future[Any] | _HandedOver, what: str) -> Any:
    """What a lane job returned (its exception, re-raised); an AssertionError naming ``what``
    if it has not ended within 280 s (within pytest-timeout's 300 s)."""
    timeout = 280
    try:
        return future.result(timeout)
    except FutureTimeout:
        raise AssertionError(
            f"the long run of {what} did not end within {timeout} s of this test's start"
        ) from None


@pytest.fixture
def long_run_result(request: pytest.FixtureRequest, _long_run_lane: dict[str, Any]) -> Any:
    """What this test's ``@long_run`` job returned (its exception, if it raised)."""
    if request.node.get_closest_marker("long_run") is None:
        raise pytest.UsageError(
            f"{request.node.nodeid} uses long_run_result without @long_run(job)"
        )
    return _lane_result(_long_run_lane[request.node.nodeid], request.node.nodeid)
