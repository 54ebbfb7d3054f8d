"""The live dashboard in a real browser: ``pieso-hil run --rerun serve`` and ``pieso-hil view --web``.

Debian's headless ``chromium`` is driven over its DevTools port on 127.0.0.1 (a small stdlib
WebSocket client below). A plot counts as drawn when the screenshot holds enough pixels of the
dashboard's series colours; the loading screen has none of them. Screenshots are kept under
``test-artifacts/``. Without chromium the tests skip, except under CI, where they fail.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from .conftest import REPO
from .emulator_helpers import wait_until
from .test_rerun import write_config
from .viewer_state import STATE_EXPRESSION, timeline_cursors

pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'rerun-sdk>=0.41')")
Image = pytest.importorskip("PIL.Image", reason="pillow (a rerun-sdk dependency) is not installed")

from pieso_hil.sinks.rerun.layout import COLORS  # noqa: E402
from pieso_hil.sinks.rerun.viewer import free_port  # noqa: E402

ARTIFACTS = REPO / "test-artifacts"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",  # WebGL on the software rasterizer, without a GPU
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-address=127.0.0.1",
    "--remote-debugging-port=0",
    "--window-size=1280,800",
]
#: sinks.rerun for a viewer without a GPU (docs/rerun-dashboard.md, "The lag, measured")
#: (the server keeps the last ~10 s for a viewer that connects late: it does not start a minute
#: behind, ingesting the run from tick 0; run.rrd keeps every tick)
SOFTWARE_VIEWER = {
    "live_rate_hz": 10.0,
    "batch_period_s": 1.0,
    "live_window_s": 10.0,
    "server_memory_limit": "256KiB",
}
# Colours that only a drawn plot puts on screen (the UI's own greys are left out).
PLOT_COLORS = ["measured", "estimated", "disturbance", "command", "pe_rate", "lateness", "compute"]


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() not in ("", "0", "false")


@pytest.fixture(scope="module")
def chromium() -> str:
    path = shutil.which("chromium")
    if path is None:
        reason = "chromium is not installed (apt-get install -y chromium; `make test` does it where it may)"
        if _in_ci():
            pytest.fail(f"{reason}: CI must run the browser test")
        pytest.skip(reason)
    return path


# -- a minimal DevTools client ------------------------------------------------------------------


class DevTools:
    """Calls DevTools methods over one WebSocket (RFC 6455 text frames, client-masked)."""

    def __init__(self, ws_url: str, timeout_s: float = 180.0) -> None:  # a loaded chromium is slow
        host_port, _, path = ws_url.removeprefix("ws://").partition("/")
        host, _, port = host_port.partition(":")
        self._sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        request = f"GET /{path} HTTP/1.1\r\nHost: {host_port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        self._sock.sendall(request.encode())
        self._buffer = b""
        while b"\r\n\r\n" not in self._buffer:
            self._buffer += self._receive()
        head, _, self._buffer = self._buffer.partition(b"\r\n\r\n")
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the WebSocket: {head[:200]!r}")
        self._next_id = 0
        self.console: list[str] = []  # the page's console and log entries, for the artefacts

    def _receive(self) -> bytes:
        data = self._sock.recv(1 << 20)
        if not data:
            raise ConnectionError("DevTools closed the WebSocket")
        return data

    def _read(self, count: int) -> bytes:
        while len(self._buffer) < count:
            self._buffer += self._receive()
        data, self._buffer = self._buffer[:count], self._buffer[count:]
        return data

    def _send(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        size = len(data)
        header = bytes([0x81]) + (
            bytes([0x80 | size])
            if size < 126
            else bytes([0x80 | 126]) + struct.pack(">H", size)
            if size < 1 << 16
            else bytes([0x80 | 127]) + struct.pack(">Q", size)
        )
        masked = (
            np.frombuffer(data, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), size)
        ).tobytes()
        self._sock.sendall(header + mask + masked)

    def _message(self) -> dict[str, Any]:
        payload = b""
        while True:
            first, second = self._read(2)
            size = second & 0x7F
            if size == 126:
                size = struct.unpack(">H", self._read(2))[0]
            elif size == 127:
                size = struct.unpack(">Q", self._read(8))[0]
            payload += self._read(size)
            if first & 0x80:  # final fragment
                return json.loads(payload)

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._next_id += 1
        self._send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:  # events arrive in between; only our reply counts
            message = self._message()
            if message.get("method") == "Runtime.consoleAPICalled":
                self.console.append(
                    " ".join(
                        str(a.get("value", a.get("description", "")))
                        for a in message["params"]["args"]
                    )
                )
            elif message.get("method") == "Log.entryAdded":
                self.console.append(
                    f"{message['params']['entry']['level']}: {message['params']['entry']['text']}"
                )
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def close(self) -> None:
        self._sock.close()


@pytest.fixture(scope="module")
def browser(chromium: str) -> Iterator[DevTools]:
    """One headless chromium with a fresh profile; its first page over DevTools."""
    profile = tempfile.mkdtemp(prefix="pieso-chromium-")
    log = open(Path(profile) / "chromium.log", "wb")
    process = subprocess.Popen(
        [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
        stdout=log,
        stderr=log,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        port_file = Path(profile) / "DevToolsActivePort"
        text = wait_until(
            lambda: port_file.exists() and port_file.read_text().strip(),
            60,
            0.05,
            what="chromium's DevTools port",
        )
        port = int(text.split()[0])
        targets = json.load(
            urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10)
        )
        page = next(t for t in targets if t["type"] == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        for domain in ("Page", "Runtime", "Log"):
            tools.call(f"{domain}.enable")
        yield tools
        tools.close()
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(20)
        log.close()
        shutil.rmtree(profile, ignore_errors=True)


def _colour_counts(png: bytes, tolerance: int = 12) -> dict[str, int]:
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3).astype(int)
    return {
        name: int(np.sum(np.all(np.abs(pixels - COLORS[name]) <= tolerance, axis=1)))
        for name in PLOT_COLORS
    }


def screenshot_of_plots(
    tools: DevTools,
    url: str,
    artifact: Path,
    server: subprocess.Popen[bytes],
    timeout_s: float = 180.0,  # a software-rendered viewer beside a loaded suite: not the subject
) -> dict[str, int]:
    """Open ``url``, wait for the viewer's canvas and then for the plots while ``server`` runs; keep the screenshot."""
    tools.call("Page.navigate", url=url)
    ready = "document.readyState === 'complete' && document.querySelector('canvas') !== null"
    wait_until(
        lambda: tools.call("Runtime.evaluate", expression=ready, returnByValue=True)["result"].get(
            "value"
        ),
        timeout_s,
        0.1,
        what="the viewer's page",
    )
    shot: dict[str, Any] = {}

    def plotted() -> bool:
        assert server.poll() is None, (
            f"the process serving the data exited with {server.returncode}"
        )
        shot["png"] = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
        shot["counts"] = _colour_counts(shot["png"])
        counts = shot["counts"]
        # the signals' plots and five series in all: the loop's timing panels may hold a flat line
        # on their axis while their first second is all start-up spike (seen under CI's load)
        drawn = {name for name, count in counts.items() if count >= 200}
        return {"measured", "estimated", "command"} <= drawn and len(drawn) >= 5

    try:
        wait_until(plotted, timeout_s, 0.5, what="the plots to be drawn")
    finally:
        if "png" in shot:
            ARTIFACTS.mkdir(exist_ok=True)
            artifact.write_bytes(shot["png"])
            artifact.with_suffix(".console.txt").write_text("\n".join(tools.console) + "\n")
            tools.console.clear()
    return shot["counts"]


def dashboard_lag(
    tools: DevTools, runs: Path, seconds: float, every_s: float = 2.0
) -> list[tuple[float, float]]:
    """(loop time, the viewer's time cursor) in s, read every ``every_s`` for ``seconds``.

    The loop's time is the wall clock since tick 0 (``sinks.rerun.loop_started_unix_s`` in the
    run's periodic run.json); the cursor is the viewer's own, on the ``time`` timeline (it
    follows the newest data it has ingested). Lag = loop time - cursor.
    """
    started: float | None = None
    readings: list[tuple[float, float]] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if started is None:
            for document in runs.glob("*/run.json"):
                with contextlib.suppress(OSError, ValueError, KeyError):
                    started = json.loads(document.read_text())["sinks"]["rerun"][
                        "loop_started_unix_s"
                    ]
        value = tools.call("Runtime.evaluate", expression=STATE_EXPRESSION, returnByValue=True)
        now = time.time()
        cursors = timeline_cursors(bytes(value["result"].get("value") or []))
        if started is not None and "time" in cursors:
            readings.append((now - started, cursors["time"] / 1e9))
        time.sleep(every_s)  # the interval between readings, not synchronisation
    return readings


#: The lag the browser test accepts, s: the 2 s target of this machine (docs/rerun-dashboard.md),
#: plus 2 s for a slower or busier machine than the one it was measured on; one batch is added.
LAG_BOUND_S = 4.0
#: s a second: how fast a viewer further behind must be closing in (the readings' cursor moves in
#: whole batches, so a fitted slope over 20 s is good to about 0.03)
CLOSING_IN = 0.05


def lag_problem(readings: list[tuple[float, float]], batch_period_s: float) -> str | None:
    """What is wrong with the viewer's lag over (loop time, cursor) readings, or None.

    The viewer must follow (its cursor moves on, never back) and either be within
    ``LAG_BOUND_S`` plus one batch (the median over the second half of the readings) or be
    closing in: its lag falling by at least ``CLOSING_IN`` s a second (a line fitted to all the
    readings). A viewer that ingests slower than the run (issue 15: 0.3 s of run a second, the
    lag growing) fails both.
    """
    if len(readings) < 4:
        return f"{len(readings)} readings of the viewer's cursor (at least 4)"
    cursors = [cursor for _, cursor in readings]
    if cursors != sorted(cursors) or cursors[-1] <= cursors[0]:
        return "the viewer's cursor did not move on with the run"
    loop_times = np.array([loop for loop, _ in readings])
    lags = loop_times - np.array(cursors)
    late = float(np.median(lags[len(lags) // 2 :]))
    slope = float(np.polyfit(loop_times, lags, 1)[0])
    if late <= LAG_BOUND_S + batch_period_s or slope <= -CLOSING_IN:
        return None
    return (
        f"the viewer is {late:.1f} s behind (median of the last {len(lags) - len(lags) // 2} "
        f"readings; at most {LAG_BOUND_S + batch_period_s:.1f} s) and not closing in (its lag "
        f"changes by {slope:+.2f} s a second; closing in: at most {-CLOSING_IN:+.2f})"
    )


# -- the tests ----------------------------------------------------------------------------------


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} spells them) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.append(address)
    return found


class _Lines:
    """Lines of a child's stdout, read without blocking past a deadline."""

    def __init__(self, process: subprocess.Popen[bytes]) -> None:
        self.process, self.text = process, b""

    def wait_for(self, needle: bytes, timeout_s: float) -> bytes:
        def found() -> bytes | None:
            assert self.process.stdout is not None
            while select.select([self.process.stdout], [], [], 0)[0]:
                chunk = os.read(self.process.stdout.fileno(), 65536)
                if not chunk:
                    break
                self.text += chunk
            for line in self.text.splitlines():
                if needle in line:
                    return line
            assert self.process.poll() is None, (
                f"exited with {self.process.returncode}: {self.text.decode()[-2000:]}"
            )
            return None

        return wait_until(found, timeout_s, 0.05, what=needle.decode())

    def rest(self) -> str:
        """Everything the child wrote, once it has exited."""
        assert self.process.stdout is not None
        self.text += self.process.stdout.read()
        return self.text.decode(errors="replace")


def _child_env() -> dict[str, str]:
    # CI=1 keeps the rerun CLI's analytics off in the children only (this test reads CI itself)
    return {**os.environ, "PYTHONUNBUFFERED": "1", "CI": "1"}


def start_served_run(
    directory: Path,
    channel: str,
    grpc_port: int,
    web_port: int,
    duration_s: float,
    *extra: str,
    rerun: dict[str, Any] | None = None,
) -> tuple[subprocess.Popen[bytes], _Lines, str]:
    """``pieso-hil run --rerun serve`` of the demo in its own session; (process, its output, the
    viewer's URL) once it has printed the URL. ``rerun``: ``sinks.rerun`` (``SOFTWARE_VIEWER``)."""
    # a software-rendered viewer keeps up with about 20 chunks a second, not with the 0.25 s
    # batches' 80: the settings docs/rerun-dashboard.md gives for such viewers (run.rrd keeps
    # every tick)
    settings = {"grpc_port": grpc_port, "web_port": web_port, **(rerun or SOFTWARE_VIEWER)}
    config = write_config(directory, channel, settings, slow_machine=True)
    command = [sys.executable, "-m", "pieso_hil", "run", str(config)]
    command += ["--duration", str(duration_s), "--out", str(directory / "runs")]
    command += ["--rerun", "serve", *extra]
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env=_child_env(),
        start_new_session=True,
    )
    lines = _Lines(process)
    try:
        line = lines.wait_for(b"rerun: web viewer at ", 60)
    except BaseException:
        os.killpg(process.pid, signal.SIGINT)
        process.wait(60)
        raise
    return process, lines, line.decode().split(" at ", 1)[1].strip()


@pytest.fixture(scope="module")
def served_run(
    tmp_path_factory: pytest.TempPathFactory, browser: DevTools
) -> Iterator[dict[str, Any]]:
    """A live run with ``--rerun serve --rerun save``, stopped with SIGINT once the browser has seen it."""
    directory = tmp_path_factory.mktemp("served")
    grpc_port, web_port = free_port(), free_port()
    process, lines, url = start_served_run(
        directory, "rr-test-serve", grpc_port, web_port, 300.0, "--rerun", "save"
    )
    try:
        yield {
            "process": process,
            "lines": lines,
            "url": url,
            "ports": (grpc_port, web_port),
            "directory": directory,
        }
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            process.wait(60)


@pytest.mark.slow
def test_the_served_dashboard_draws_its_plots_in_chromium(
    served_run: dict[str, Any], browser: DevTools
) -> None:
    grpc_port, web_port = served_run["ports"]
    assert (
        served_run["url"]
        == f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
    )
    # both servers listen on loopback only
    assert _listening(grpc_port) == ["0100007F"] and _listening(web_port) == ["0100007F"]
    counts = screenshot_of_plots(
        browser, served_run["url"], ARTIFACTS / "rerun-serve.png", served_run["process"]
    )
    assert counts["measured"] >= 200 and counts["estimated"] >= 200, counts
    # the lag, read from the viewer's own cursor over 20 s: the viewer follows, and is near the
    # present or closing in on it (docs/rerun-dashboard.md; bench/dashboard_lag.py measures it
    # at 60 s and 300 s)
    readings = dashboard_lag(browser, served_run["directory"] / "runs", 20.0)
    (ARTIFACTS / "rerun-serve.lag.txt").write_text(
        "".join(f"loop {t:.2f} s  viewer {c:.2f} s  lag {t - c:.2f} s\n" for t, c in readings)
    )
    problem = lag_problem(readings, float(SOFTWARE_VIEWER["batch_period_s"]))
    assert problem is None, f"{problem}: {readings}"

    process = served_run["process"]
    signalled = time.monotonic()
    os.killpg(process.pid, signal.SIGINT)  # the service stops cleanly and writes its results
    code = process.wait(60)
    with (ARTIFACTS / "rerun-serve.lag.txt").open("a") as report:
        report.write(f"SIGINT to exit {time.monotonic() - signalled:.2f} s, Chromium attached\n")
    assert code == 130, served_run["lines"].rest()[-3000:]
    (run_dir,) = (served_run["directory"] / "runs").iterdir()
    sink = json.loads((run_dir / "run.json").read_text())["sinks"]["rerun"]
    assert (
        sink["modes"] == ["save", "serve"]
        and sink["errors"] == 0
        and sink["url"] == served_run["url"]
    )
    assert (run_dir / "run.rrd").stat().st_size > 0
    served_run["run_dir"] = run_dir


@pytest.mark.slow
def test_view_serves_a_saved_run_to_chromium(served_run: dict[str, Any], browser: DevTools) -> None:
    run_dir = served_run.get("run_dir")
    if run_dir is None:
        pytest.fail("the served run did not finish (see the test before)")
    web_port, grpc_port = free_port(), free_port()
    command = [
        sys.executable,
        "-m",
        "pieso_hil",
        "view",
        str(run_dir),
        "--web",
        "--port",
        str(web_port),
        "--grpc-port",
        str(grpc_port),
    ]
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env=_child_env(),
        start_new_session=True,
    )
    try:
        line = _Lines(process).wait_for(b"web viewer at ", 60).decode()
        url = line.split(" at ", 1)[1].split(" (", 1)[0]
        assert _listening(web_port) == ["0100007F"] and _listening(grpc_port) == ["0100007F"]
        counts = screenshot_of_plots(browser, url, ARTIFACTS / "rerun-view.png", process)
        assert counts["measured"] >= 200, counts
    finally:
        os.killpg(process.pid, signal.SIGINT)
        process.wait(30)


def test_the_lag_check_fails_a_viewer_that_falls_behind() -> None:
    """``lag_problem`` on made-up readings (loop time, cursor), every 2 s, 1 s batches."""
    loop = [20.0 + 2.0 * k for k in range(10)]
    assert lag_problem([(t, t - 1.5) for t in loop], 1.0) is None  # steady, near the present
    catching_up = [(t, t - 12.0 + 1.0 * k) for k, t in enumerate(loop)]  # 12 s behind, closing
    assert lag_problem(catching_up, 1.0) is None
    ingesting_slower = [(t, 1.25 + 0.3 * (t - 20.0)) for t in loop]  # issue 15: 0.3 s of run a s
    assert "not closing in" in str(lag_problem(ingesting_slower, 1.0))
    slowly_closing = [(t, t - 17.0 + 0.2 * k) for k, t in enumerate(loop)]  # -0.1 s a second
    assert lag_problem(slowly_closing, 1.0) is None
    steady_far = [(t, t - 8.0) for t in loop]
    assert "8.0 s behind" in str(lag_problem(steady_far, 1.0))
    assert "did not move on" in str(lag_problem([(t, 5.0) for t in loop], 1.0))
    assert "readings" in str(lag_problem(catching_up[:3], 1.0))
