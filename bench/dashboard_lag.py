"""How far behind the live run a web viewer draws: a served run read by headless Chromium.

Run with pytest (it borrows the browser test's fixtures), inside the loopback-only namespace::

    CI=1 tools/isolated .venv/bin/python -m pytest -p no:cacheprovider -q -s bench/dashboard_lag.py

``PIESO_LAG_RUN_S`` (default 300) is how long the run is read; ``PIESO_LAG_RERUN`` (JSON) the
``sinks.rerun`` settings (default: the browser test's ``SOFTWARE_VIEWER``). It prints one line a
reading (loop time, the viewer's cursor, their difference) and the lag at 60 s and at the end.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
from pathlib import Path

import pytest

from tests.test_rerun_browser import (  # noqa: F401  (browser, chromium: the fixtures)
    ARTIFACTS,
    SOFTWARE_VIEWER,
    browser,
    chromium,
    dashboard_lag,
    free_port,
    screenshot_of_plots,
    start_served_run,
)


@pytest.mark.timeout(1800)  # a 300 s reading after the page's load, not pytest-timeout's 300 s
def test_dashboard_lag(tmp_path: Path, browser) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    seconds = float(os.environ.get("PIESO_LAG_RUN_S", "300"))
    settings = json.loads(os.environ.get("PIESO_LAG_RERUN", "null")) or SOFTWARE_VIEWER
    process, _, url = start_served_run(
        tmp_path, "rr-bench-lag", free_port(), free_port(), seconds + 120, rerun=settings
    )
    try:
        screenshot_of_plots(browser, url, ARTIFACTS / "bench-lag.png", process)
        readings = dashboard_lag(browser, tmp_path / "runs", seconds, every_s=5.0)
    finally:
        os.killpg(process.pid, signal.SIGINT)
        process.wait(60)
    print(f"\nsinks.rerun: {settings}")
    for loop_s, cursor_s in readings:
        print(f"loop {loop_s:7.1f} s  viewer {cursor_s:7.1f} s  lag {loop_s - cursor_s:6.2f} s")
    at_60 = next((t - c for t, c in readings if t >= 60.0), None)
    lags = [t - c for t, c in readings]
    last_minute = [t - c for t, c in readings if t >= readings[-1][0] - 60.0]
    print(f"lag at 60 s: {at_60}")
    print(f"lag at the end ({readings[-1][0]:.0f} s): {lags[-1]:.2f} s")
    print(
        f"the last minute: median {statistics.median(last_minute):.2f} s, max {max(last_minute):.2f} s"
    )
