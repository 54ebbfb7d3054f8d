"""How a run ends when something fails around the loop: a second signal while the results are
written, a CAN recorder's tap that raises, a bus that fails while the drive is brought up, a stop
of several drives whose first waits for its fault bits.

Each runs :class:`Service` in process on a python-can virtual bus against the in-process emulator
(the kernel here has no CAN); what goes wrong is injected at a chosen tick by a sink the loop
offers every tick to (the loop's own thread: no timing decides when), or by a virtual bus whose
``send`` or ``recv`` raises as python-can's interfaces do."""

from __future__ import annotations

import json
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
import yaml
from can.interfaces.virtual import VirtualBus

import drivers.base
import pieso_hil.runtime.service as service_module
from drivers.pme1r import PME1RCodec, PME1RRequest
from pieso_hil.config import RunConfig, load_config
from pieso_hil.exit_codes import ExitCode
from pieso_hil.runtime.axis import Axis
from pieso_hil.runtime.documents import RunOutcome
from pieso_hil.runtime.service import Service
from tests.conftest import CONFIGS, demo_config
from tests.emulator_helpers import sniffer, unique_channel
from tests.faults.conftest import assert_motor_safe

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml and arm6_demo.yaml
AT_TICK = 50  # the tick whose offer injects the fault
COMMAND_ID = 0x200 + 1  # PME1R_Command of node 1 (drivers/pme1r.dbc)


class _AtTick:
    """A sink that calls ``action(axis)`` when the loop offers it its ``at``-th tick."""

    name = "at_tick"

    def __init__(self, axis: Axis, at: int, action: Callable[[Axis], None]) -> None:
        self.axis, self.at, self.action, self.offered = axis, at, action, 0

    def open(self) -> None: ...

    def all_open(self) -> None: ...

    def close(self) -> None: ...

    def stats(self) -> dict[str, Any]:
        return {}

    def offer(self, item: Any) -> None:
        self.offered += 1
        if self.offered == self.at:
            self.action(self.axis)


@pytest.fixture
def at_tick(monkeypatch: pytest.MonkeyPatch) -> Callable[[Callable[[Axis], None], str], None]:
    """``at_tick(action, drive)``: every run's drive named ``drive`` (``""``: each) gets an
    :class:`_AtTick` sink calling ``action`` at tick :data:`AT_TICK`."""

    def arm(action: Callable[[Axis], None], drive: str = "") -> None:
        opened = service_module.open_recordings

        def open_recordings(axes: list[Axis]) -> None:
            opened(axes)
            for axis in axes:
                if drive in ("", axis.name):
                    axis.sinks.append(_AtTick(axis, AT_TICK, action))

        monkeypatch.setattr(service_module, "open_recordings", open_recordings)

    return arm


class _Escaped(BaseException):
    """A signal reached the handlers the run found installed (it had restored them)."""


@pytest.fixture
def escaping_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`_Escaped` outside a run's own handlers: a signal that
    reaches them fails the test instead of ending pytest."""

    def escape(signum: int, frame: Any) -> None:
        raise _Escaped(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, escape) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(
    tmp_path: Path, duration_s: float, service: type[Service] = Service, **sections: Any
) -> tuple[RunOutcome, dict[str, Any]]:
    config = load_config(
        demo_config(tmp_path, unique_channel("stop"), sinks={"status_line": "off"}, **sections),
        RunConfig,
    )
    outcome = service(config, duration_s=duration_s, out_dir=tmp_path / "runs").run()
    assert outcome.run_dir is not None
    return outcome, json.loads((outcome.run_dir / "run.json").read_text())


# --- a second signal while the results are written ---------------------------------------------
@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_second_signal_while_the_results_are_written_does_not_lose_them(
    tmp_path: Path, at_tick: Any, escaping_signals: None, second: signal.Signals
) -> None:
    """Ctrl-C at tick 50 stops the run; Ctrl-C again (or a SIGTERM) while the stop writes the
    results (the validation takes a while) is the same stop: the final files are written, they
    say SIGINT, exit 130. Before: the run's handlers were gone by then, so the second Ctrl-C
    raised KeyboardInterrupt and a SIGTERM killed the process, without the final files."""

    class SignalledAtTheResults(Service):
        def write_results(
            self, reason: str | None, validation: bool = True
        ) -> dict[str, dict[str, Any]]:
            if reason != "running":  # the final write
                signal.raise_signal(second)
            return super().write_results(reason, validation)

    at_tick(lambda axis: signal.raise_signal(signal.SIGINT))
    try:
        outcome, run = _run(tmp_path, 30.0, SignalledAtTheResults)
    except _Escaped as escaped:
        pytest.fail(f"{escaped} during the results escaped the run")
    assert outcome.reason == "SIGINT" and outcome.exit_code == ExitCode.SIGINT
    assert run["reason"] == "SIGINT" and run["fault"] is None and run["traceback"] is None
    assert run["loop"]["ticks"] == AT_TICK
    identified = yaml.safe_load((outcome.run_dir / "identified.yaml").read_text())  # type: ignore[operator]
    assert "validation" in identified  # the final write, not a periodic one
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- the CAN recorder's tap raises -------------------------------------------------------------
def test_a_can_recorder_tap_that_raises_loses_frames_from_the_log_only(
    tmp_path: Path, at_tick: Any
) -> None:
    """From tick 50 the frame tap (can.log's recorder) raises on every frame: each frame still
    goes out and is read, the run completes, and the stop's zero and disable both reach the
    drive; run.json says can.log is incomplete. Before: the tap's error read as a failed send,
    then stopped the run as an exception, and raised out of deactivate between its zero and its
    disable, so the drive stayed enabled until its own watchdog tripped."""

    def broken(message: can.Message) -> None:
        raise RuntimeError("the recorder broke")

    def break_tap(axis: Axis) -> None:
        axis.drive.frame_tap = broken

    at_tick(break_tap)
    outcome, run = _run(tmp_path, 1.5)
    assert outcome.exit_code == ExitCode.OK and run["reason"] == "completed", run["fault"]
    assert run["commands"]["send_failures"] == 0
    assert run["commands"]["sent"] == run["loop"]["ticks_run"]
    assert any(
        "can.log is incomplete" in w and "the recorder broke" in w for w in run["warnings"]
    ), run["warnings"]
    assert run["emulator"]["watchdog_trips"] == 0 and run["emulator"]["faults"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- a bus that fails while the drive is brought up --------------------------------------------
class _FailingBus(VirtualBus):
    """A virtual bus whose ``send`` of command frame ``fail_command`` (0: the first) raises
    ``can.CanOperationError`` as socketcan's full transmit queue does, and whose receives raise
    as a socketcan interface that went down does, from receive ``fail_receive`` on."""

    fail_command: int | None = None
    fail_receive: int | None = None

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.commands = self.receives = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == COMMAND_ID and not msg.is_extended_id:
            index, self.commands = self.commands, self.commands + 1
            if index == self.fail_command:
                raise can.CanOperationError("Failed to transmit: Transmit buffer full")
        super().send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        index, self.receives = self.receives, self.receives + 1
        if self.fail_receive is not None and index >= self.fail_receive:
            raise can.CanOperationError("Error receiving: [Errno 100] Network is down")
        return super()._recv_internal(timeout)


@pytest.fixture
def failing_bus(monkeypatch: pytest.MonkeyPatch) -> type[_FailingBus]:
    """The drive's bus is a :class:`_FailingBus` (set its class attributes before the run)."""

    class Bus(_FailingBus):
        pass

    def open_failing(config: dict[str, Any]) -> can.BusABC:
        return Bus(**{k: v for k, v in config.items() if k not in ("interface", "ignore_config")})

    monkeypatch.setattr(drivers.base, "open_bus", open_failing)  # where the drive looks it up
    return Bus


def test_a_zero_that_cannot_be_sent_while_the_drive_enables_refuses_the_enable(
    tmp_path: Path, failing_bus: type[_FailingBus]
) -> None:
    """The drive takes 0.3 s to confirm its enable; the first zero that holds it meanwhile (command
    frame 2, after the enable's own two) meets a full transmit queue: the enable is refused (the
    drive disabled again), a fault ``activate`` that names the send, exit 1, no traceback, no
    tick run. Before: the BusError left the bring-up as an unexpected exception (code
    ``exception``, a traceback in run.json)."""
    failing_bus.fail_command = 2
    outcome, run = _run(tmp_path, 2.0, emulator_yaml={"timing": {"enable_delay": 0.3}})
    assert outcome.exit_code == ExitCode.FAILURE and run["reason"] == "fault"
    fault = run["fault"]
    assert fault["code"] == "activate", fault
    assert "holding it at zero" in fault["message"] and "Transmit buffer full" in fault["message"]
    assert run["traceback"] is None and run["loop"]["ticks"] == 0
    assert run["emulator"]["enabled"] is False and run["emulator"]["watchdog_trips"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


def test_a_bus_that_fails_before_the_first_feedback_is_a_bus_error_not_an_exception(
    tmp_path: Path, failing_bus: type[_FailingBus]
) -> None:
    """The interface goes down right after configure: the wait for the first feedback ends with
    the fault ``bus_error`` naming the receive, exit 1, no traceback, the drive never enabled.
    Before: the BusError left the wait as an unexpected exception (a traceback in run.json)."""
    failing_bus.fail_receive = 0
    outcome, run = _run(tmp_path, 2.0)
    assert outcome.exit_code == ExitCode.FAILURE and run["reason"] == "fault"
    fault = run["fault"]
    assert fault["code"] == "bus_error" and "Network is down" in fault["message"], fault
    assert run["traceback"] is None and run["loop"]["ticks"] == 0
    assert run["emulator"]["enabled"] is False and run["emulator"]["enabled_at"] is None


# --- several drives: every zero before any wait for fault bits ---------------------------------
def test_a_stop_zeroes_every_drive_before_waiting_for_one_drive_s_fault_bits(
    tmp_path: Path, at_tick: Any
) -> None:
    """Two drives on one bus, ``stop_all``. At tick 50 another node disables j1 (its status says
    "not enabled", its heartbeats name no fault bits): a drive_fault of j1 that the stop waits
    HEARTBEAT_WAIT_S (0.25 s) to name. j2's zero and disable go out right after j1's, not after
    that wait: fewer than 10 of j2's samples (100 ms) pass between j1's disable and j2's. Before:
    25 (j2 held its last excitation step for 0.25 s, beyond a real drive's 0.1 s watchdog)."""
    document = yaml.safe_load((CONFIGS / "arm6_demo.yaml").read_text())
    emulator = yaml.safe_load((CONFIGS / "emulator" / "pme1r_demo.yaml").read_text())
    emulator["timing"]["watchdog_timeout"] = 2.0  # not this test's subject: a loaded machine
    (tmp_path / "emulator.yaml").write_text(yaml.safe_dump(emulator))
    channel = unique_channel("stop")
    document["emulator"]["config"] = str(tmp_path / "emulator.yaml")
    document["bus"]["channel"] = channel
    document["safety"]["feedback_timeout_ticks"] = 200
    document["sinks"] = {"status_line": "off"}
    document["drives"] = [
        {"drive": {"name": "j1", "node_id": 1}},
        {"drive": {"name": "j2", "node_id": 2}},
    ]
    (tmp_path / "run.yaml").write_text(yaml.safe_dump(document))
    config = load_config(tmp_path / "run.yaml", RunConfig)
    codec_1, codec_2 = PME1RCodec(1), PME1RCodec(2)
    with sniffer(channel) as seen, sniffer(channel) as panel:
        at_tick(lambda axis: panel.send(codec_1.request(PME1RRequest.DISABLE)), "j1")
        outcome = Service(config, duration_s=30.0, out_dir=tmp_path / "runs").run()
        frames = []
        while (frame := seen.recv(0.0)) is not None:
            frames.append(frame)
    run = json.loads((outcome.run_dir / "run.json").read_text())  # type: ignore[operator]
    assert run["reason"] == "fault" and run["fault"]["drive"] == "j1", run["fault"]
    assert run["fault"]["code"] == "drive_fault", run["fault"]
    disable = bytes([PME1RRequest.DISABLE])

    def last(frame_id: int) -> int:
        return max(
            i for i, f in enumerate(frames) if f.arbitration_id == frame_id and f.data == disable
        )

    feedback_2 = codec_2.frame_id("PME1R_Feedback")
    between = frames[
        last(codec_1.frame_id("PME1R_Control")) : last(codec_2.frame_id("PME1R_Control"))
    ]
    samples = sum(1 for f in between if f.arbitration_id == feedback_2)
    assert samples < 10, f"{samples} samples of j2 between j1's disable and j2's"
    for name in ("j1", "j2"):
        drive = json.loads((outcome.run_dir / name / "run.json").read_text())  # type: ignore[operator]
        assert_motor_safe(drive["emulator"], MAX_COMMAND)


# --- a motor already outside its windows ---------------------------------------------------------
#: a position window the emulated motor, at rest at 0 rad, starts outside of
OUTSIDE = {
    "safety": {"position_window": [1.0, 80.0]},
    "excitation": {"position_window": [2.0, 70.0]},
}


def test_a_motor_already_outside_its_position_window_is_not_enabled(tmp_path: Path) -> None:
    """The first feedback is checked against the windows before the enable: a motor already
    outside is that run's fault, and the drive is never enabled (until 2026-12-25 it was enabled,
    then stopped by the loop's first tick)."""
    outcome, run = _run(tmp_path, 2.0, **OUTSIDE)
    assert outcome.exit_code == ExitCode.FAILURE and run["reason"] == "fault"
    fault = run["fault"]
    assert fault["code"] == "position_window" and "[1, 80] rad" in fault["message"], fault
    assert run["traceback"] is None and run["loop"]["ticks_run"] == 0
    assert run["emulator"]["enabled_at"] is None and run["emulator"]["enabled"] is False


def test_a_bandwidth_above_one_over_the_sample_period_is_warned_of(tmp_path: Path) -> None:
    """Beyond bandwidth x period = 1 a lost or late sample slows the observer's decay well below
    its design (docs/observer.md): the run says so in run.json's warnings."""
    _, run = _run(tmp_path, 0.5, observer={"bandwidth": 150.0})
    (warning,) = [w for w in run["warnings"] if "observer.bandwidth" in w]
    assert warning.startswith("observer.bandwidth 150 rad/s times the sample period 0.01 s is 1.5")
    (tmp_path / "default").mkdir()
    _, quiet = _run(tmp_path / "default", 0.5)
    assert not any("observer.bandwidth" in w for w in quiet["warnings"])
