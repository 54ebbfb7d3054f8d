"""Scale: N emulated drives on one bus, served by one process at 100 Hz.

The rig: a python-can-remote server on 127.0.0.1 carries the bus; ``pieso-sim --drives N`` emulates
N ODrive axes (CANSimple: node ids 0..63; the PME1R protocol's 4-bit node id caps a bus at 16) in
a process of its own, so the emulators' physics does not share the loop's GIL. This process runs
one read-update-write loop on absolute deadlines: one :class:`drivers.shared_bus.SharedBus` drains
the bus and routes frames by id to each drive; every drive has its own pipeline (observer,
excitation, monitors) and command bound, exactly as ``pieso-hil run`` builds them.

Figures per N: tick wall and CPU time (p50, p99), lateness, overruns and missed deadlines, frames
per second on the bus (a 1 Mbit/s bus carries about 8,000 standard 8-byte frames a second), lost
samples, the CPU share of each process (loop, emulators, bus server), and the identification error.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pieso_hil.core.observer import ObserverDiverged

REPO = Path(__file__).resolve().parents[1]
#: frames a 1 Mbit/s classic CAN bus carries per second with 8-byte standard frames (~125 bits each)
BUS_FRAMES_PER_S_1MBIT = 8000
#: the axes' feedback watchdog, ticks (the service's default is 3; the tests' tolerant value here)
FEEDBACK_TIMEOUT_TICKS = 20


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid``, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_port(port: int, process: subprocess.Popen[Any], timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the bus server exited with {process.returncode}")
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)  # polling interval of a bounded wait
    raise RuntimeError("the bus server did not listen within 20 s")


def _stop(process: subprocess.Popen[Any]) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)


@contextlib.contextmanager
def rig(
    drives: int, folder: Path, final: dict[str, Any]
) -> Iterator[tuple[str, subprocess.Popen[str], subprocess.Popen[bytes], list[list[float]]]]:
    """The bus server and ``pieso-sim --drives N`` on it; yields (address, emulators, server, true
    parameters); at the end ``final["drives"]`` holds each emulated drive's stats."""
    port = _free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "can_remote",
            "--interface",
            "virtual",
            "--channel",
            f"scale-{os.getpid()}-{drives}",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    emulators: subprocess.Popen[str] | None = None
    try:
        _wait_port(port, server)
        address = f"127.0.0.1:{port}"
        emulator = yaml.safe_load((REPO / "configs" / "emulator" / "odrive.yaml").read_text())
        emulator |= {"node_id": 0, "bus": {"interface": "remote", "channel": address}}
        # Drive.activate blocks until its drive confirms (up to a heartbeat, 0.1 s), and nothing feeds
        # the drives already active meanwhile: their watchdogs must outlast the others' activation
        emulator["timing"]["watchdog_timeout"] = 0.5 + 0.15 * drives
        path = folder / "emulators.yaml"
        path.write_text(yaml.safe_dump(emulator))
        emulators = subprocess.Popen(
            [sys.executable, "-m", "sim", "--config", str(path), "--drives", str(drives)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            cwd=REPO,
        )
        assert emulators.stdout is not None
        started = json.loads(emulators.stdout.readline())
        true = started["true_parameters"] if drives > 1 else [started["true_parameters"]]
        yield address, emulators, server, true
    finally:
        if emulators is not None:
            _stop(emulators)
            lines = (emulators.stdout.read() if emulators.stdout else "").strip().splitlines()
            stopped = json.loads(lines[-1]) if lines else {}
            final["drives"] = stopped.get("drives", [stopped] if stopped else [])
        _stop(server)


def _run_config(address: str, node_id: int) -> Any:
    from pieso_hil.config import RunConfig

    document = yaml.safe_load((REPO / "configs" / "odrive_can0.yaml").read_text())
    document["bus"] = {"interface": "remote", "channel": address}
    document["drive"] |= {"name": f"axis-{node_id}", "node_id": node_id}
    document["identification"]["stop_when_converged"] = False
    return RunConfig.model_validate(document)


class _TimedIO:
    """Counts the wall time spent in ``bus.send`` and ``bus.recv`` (the transport's share of a tick)."""

    def __init__(self, bus: Any) -> None:
        self.seconds = 0.0
        self.calls = 0
        send, recv = bus.send, bus.recv

        def timed_send(msg: Any, timeout: float | None = None) -> None:
            started = time.perf_counter()
            try:
                send(msg, timeout)
            finally:
                self.seconds += time.perf_counter() - started
                self.calls += 1

        def timed_recv(timeout: float | None = None) -> Any:
            started = time.perf_counter()
            try:
                return recv(timeout)
            finally:
                self.seconds += time.perf_counter() - started

        bus.send, bus.recv = timed_send, timed_recv


class _Axis:
    """One drive and its pipeline in the shared loop: the service's read-observe-decide-write."""

    def __init__(self, shared: Any, node_id: int, address: str) -> None:
        from drivers.odrive import ODriveDrive
        from drivers.odrive_cansimple import ODriveCodec
        from pieso_hil.runtime.safety import SafetyMonitor, SafetySettings
        from pieso_hil.runtime.wiring import build_pipeline

        self.config = _run_config(address, node_id)
        drive = self.config.drive
        port = shared.port(ODriveCodec(node_id).owns, name=f"axis-{node_id}")
        self.drive = ODriveDrive(
            bus=port,
            node_id=node_id,
            input_limit=drive.input_limit,
            sample_period=drive.sample_period_s,
            activate_timeout=2.0,
        )
        self.pipeline = build_pipeline(self.config)
        # the service's watchdog and bound; 20 ticks as in the tests (the rig shares 2 cores with the loop)
        self.safety = SafetyMonitor(
            SafetySettings(
                max_command=self.config.safety.max_command,
                feedback_timeout_ticks=FEEDBACK_TIMEOUT_TICKS,
                loop_period_s=1.0 / self.config.loop.rate_hz,
            )
        )
        self.lost = self.repeated = self.rejected = self.samples = 0
        self.last_sample_tick = 0
        self.newest_received: float | None = None
        self.max_stale_ticks = 0
        self.fault: str | None = None

    def tick(self, ticks: int) -> None:
        """One read-observe-decide-write at the loop's ``ticks``-th tick run (skipped deadlines not counted)."""
        if self.fault is not None:
            return
        result = self.drive.read()
        if self.drive.state.name != "ACTIVE":
            self._stop(self.drive.last_error or self.drive.state.name)
            return
        self.lost += result.lost_samples
        self.repeated += result.repeated_samples
        self.rejected += result.rejected_frames
        pipeline, drive = self.pipeline, self.drive
        newest = None
        try:
            for sample in result.samples:
                if pipeline.take_sample(
                    sample.sample_time,
                    sample.position,
                    sample.velocity,
                    sample.counter,
                    drive.sample_period,
                ) in ("started", "observed"):
                    newest = sample
                    self.samples += 1
        except ObserverDiverged as error:
            self._stop(f"observer_diverged: {error}")
            return
        if newest is not None:
            self.last_sample_tick, self.newest_received = ticks, newest.received_at
        self.max_stale_ticks = max(self.max_stale_ticks, ticks - self.last_sample_tick)
        fault = self.safety.check_feedback(
            0.0, time.monotonic(), self.newest_received, ticks - self.last_sample_tick
        )
        if fault is not None:
            self._stop(f"{fault.code}: {fault.message}")
            return
        command = pipeline.command
        if newest is not None:
            command = pipeline.decide(newest.sample_time, newest.position, newest.velocity)
        command = self.safety.clamp(command)
        drive.command(command)
        pipeline.sent(drive.wire_value(command))

    def _stop(self, reason: str) -> None:
        """The service's safe stop for this axis alone: zero, disable; the others run on."""
        self.fault = reason
        self.drive.deactivate()

    def relative_error(self, true: list[float]) -> float:
        theta = self.pipeline.identification.observer.theta_hat
        reference = np.asarray(true[: len(theta)])
        return float(np.linalg.norm(theta - reference) / np.linalg.norm(reference))


def measure(drives: int, seconds: float, rate_hz: float = 100.0) -> dict[str, Any]:
    """One rig of ``drives`` axes for ``seconds`` s at ``rate_hz``; the figures."""
    import can

    from drivers.shared_bus import SharedBus
    from pieso_hil.runtime.clock import DeadlineClock

    final: dict[str, Any] = {}
    with (
        tempfile.TemporaryDirectory() as folder,
        rig(drives, Path(folder), final) as (address, emulators, server, true),
    ):
        bus = can.Bus(interface="remote", channel=address)
        io = _TimedIO(bus)
        shared = SharedBus(bus)
        axes = [_Axis(shared, node_id, address) for node_id in range(drives)]
        try:
            for axis in axes:
                axis.drive.configure()
            for axis in axes:
                axis.drive.activate()
            for axis in axes:
                axis.drive.read()  # what queued while the others activated is not this run's
            clock = DeadlineClock(1.0 / rate_hz)
            ticks = int(round(seconds * rate_hz))
            cpu_before = {
                "loop": time.process_time(),
                "emulators": _cpu_s(emulators.pid),
                "server": _cpu_s(server.pid),
            }
            wall_before = time.monotonic()
            received_before, sent_before = shared.received, sum(a.drive.frames_sent for a in axes)
            own = np.full(ticks, np.nan)  # per tick: wall time less the time in bus I/O, s
            io_before_loop, sends_before_loop = io.seconds, io.calls
            clock.start()
            while clock.stats.ticks < ticks:
                lateness = clock.wait()
                started, io_before = time.perf_counter(), io.seconds
                for axis in axes:
                    axis.tick(clock.stats.ticks_run)
                own[clock.stats.ticks] = time.perf_counter() - started - (io.seconds - io_before)
                clock.done(lateness)
            wall = time.monotonic() - wall_before
            cpu = {
                "loop": time.process_time() - cpu_before["loop"],
                "emulators": _cpu_s(emulators.pid) - cpu_before["emulators"],
                "server": _cpu_s(server.pid) - cpu_before["server"],
            }
            io_per_send = (io.seconds - io_before_loop) / max(1, io.calls - sends_before_loop)
            frames = (shared.received - received_before) + (
                sum(a.drive.frames_sent for a in axes) - sent_before
            )
        finally:
            for axis in axes:
                axis.drive.close()
            shared.shutdown()
    loop = clock.stats.summary()
    errors = [axis.relative_error(t) for axis, t in zip(axes, true) if axis.fault is None] or [
        math.nan
    ]
    return {
        "drives": drives,
        "seconds": seconds,
        **{
            k: loop[k]
            for k in (
                "ticks",
                "ticks_run",
                "overruns",
                "missed_deadlines",
                "compute_p50_us",
                "compute_p99_us",
                "tick_cpu_p50_us",
                "tick_cpu_p99_us",
                "lateness_p50_us",
                "lateness_p99_us",
            )
        },
        # the bus's own cost is the transport's (python-can-remote here: a websocket per frame); the
        # loop's work without it is what a SocketCAN interface would leave
        "work_without_bus_io_p50_us": float(np.nanpercentile(own, 50)) * 1e6,
        "work_without_bus_io_p99_us": float(np.nanpercentile(own, 99)) * 1e6,
        "bus_io_us_per_sent_frame": 1e6 * io_per_send,  # receive time included
        "bus_frames_per_s": frames / wall,
        "bus_load_1mbit_percent": 100.0 * frames / wall / BUS_FRAMES_PER_S_1MBIT,
        # ODrive frames carry no counter: the driver estimates losses from the period (jitter beyond
        # half a period costs one phantom loss); the received rate per axis tells what arrived
        "samples_lost_estimated": sum(a.lost for a in axes),
        "emulator_watchdog_trips": sum(
            int(d.get("watchdog_trips", 0)) for d in final.get("drives", [])
        ),
        "samples_per_axis_per_s": sum(a.samples for a in axes) / drives / wall,
        "max_ticks_without_a_sample": max(a.max_stale_ticks for a in axes),
        "cpu_percent": {name: 100.0 * value / wall for name, value in cpu.items()},
        "relative_error_median": float(np.median(errors)),
        "relative_error_max": float(np.max(errors)),
        "unrouted_frames": shared.unrouted,
        "axes_stopped": [
            axis.fault for axis in axes if axis.fault is not None
        ],  # by the watchdog, a drive fault, divergence
    }


def main(drive_counts: tuple[int, ...] = (1, 4, 16, 32), seconds: float = 30.0) -> dict[str, Any]:
    print(
        f"Scale: N ODrive axes on one bus (python-can-remote on 127.0.0.1), one loop at 100 Hz, {seconds:g} s each;"
    )
    print(
        "  emulators in one process of their own (pieso-sim --drives N); CPU % of one core per process"
    )
    results: dict[str, Any] = {"runs": []}
    for drives in drive_counts:
        figures = measure(drives, seconds)
        results["runs"].append(figures)
        cpu = figures["cpu_percent"]
        print(
            f"  {drives:>2} drives | tick wall p50 {figures['compute_p50_us']:5.0f} us p99 {figures['compute_p99_us']:6.0f} us | CPU p50 {figures['tick_cpu_p50_us']:5.0f} us"
            f" | without bus I/O p50 {figures['work_without_bus_io_p50_us']:5.0f} us p99 {figures['work_without_bus_io_p99_us']:6.0f} us"
            f" | overruns {figures['overruns']} missed {figures['missed_deadlines']} of {figures['ticks']} | axes stopped {len(figures['axes_stopped'])}"
        )
        print(
            f"           | bus {figures['bus_frames_per_s']:5.0f} frames/s ({figures['bus_load_1mbit_percent']:.0f} % of 1 Mbit/s), bus I/O {figures['bus_io_us_per_sent_frame']:.0f} us per frame sent (receives included)"
            f" | {figures['samples_per_axis_per_s']:5.1f} samples/s per axis | drive watchdog trips {figures['emulator_watchdog_trips']}"
            f" | CPU loop {cpu['loop']:.0f} % emulators {cpu['emulators']:.0f} % bus server {cpu['server']:.0f} % | error median {100 * figures['relative_error_median']:.1f} %"
        )
    runs = [r for r in results["runs"] if r["tick_cpu_p50_us"] is not None]
    if len(runs) >= 2:
        # tick CPU = fixed + per_drive * N: the slope is what one more drive costs
        per_drive, fixed = np.polyfit(
            [r["drives"] for r in runs], [r["tick_cpu_p50_us"] for r in runs], 1
        )
        results["cpu_per_drive_us"], results["cpu_fixed_us"] = float(per_drive), float(fixed)
        results["cpu_limit_drives_at_100hz"] = (
            int((1e4 - fixed) / per_drive) if per_drive > 0 else None
        )
        results["bus_limit_drives_at_100hz_1mbit"] = (
            BUS_FRAMES_PER_S_1MBIT // 210
        )  # 100 estimates + 100 commands + 10 heartbeats
        print(
            f"  tick CPU = {fixed:.0f} us + {per_drive:.0f} us per drive: the loop's CPU limit at 100 Hz is about {results['cpu_limit_drives_at_100hz']} drives;"
            f" a 1 Mbit/s bus carries about {results['bus_limit_drives_at_100hz_1mbit']} such axes (210 frames/s each)"
        )
    return results


if __name__ == "__main__":
    main(seconds=float(sys.argv[1]) if len(sys.argv) > 1 else 30.0)
