"""The fault matrix, the drive: it reports a fault; CAN sends fail (python-can raises).

The drive fault runs the real CLI with the emulator's ``drive_fault`` knob from an ``onset``. The
send failures run :class:`Service` in process with the drive's bus replaced by a python-can virtual
bus whose ``send`` raises ``can.CanOperationError`` on chosen command frames (the kernel here has no
CAN; tests/test_socketcan.py fills a real transmit queue on vcan0)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

import drivers.base
from drivers.base import Lifecycle
from drivers.errors import DriveError
from drivers.pme1r import PME1RDrive, PME1RFault
from pieso_hil.config import RunConfig, load_config
from pieso_hil.runtime.documents import RunOutcome
from pieso_hil.runtime.service import Service
from tests.conftest import demo_config, run_cli
from tests.emulator_helpers import TOLERANT_WATCHDOG_S, emulator_on, unique_channel, wait_until
from tests.faults.conftest import assert_motor_safe

MAX_COMMAND = 2.0  # V, safety.max_command of configs/pme1r_demo.yaml
MAX_SEND_FAILURES = 3  # the default of safety.max_send_failures
COMMAND_ID = 0x200 + 1  # PME1R_Command of node 1 (drivers/pme1r.dbc)


# --- the drive reports a fault ----------------------------------------------------------------------
def test_a_drive_fault_zeroes_deactivates_and_reports_its_bits(tmp_path: Path) -> None:
    """The amplifier faults at 2 s: the run stops with drive_fault, the command zero and the drive
    disabled, and the report carries the heartbeat's bits (AMPLIFIER_FAULT), even though the
    feedback's status says "faulted" before the heartbeat names why; exit 1."""
    config = demo_config(
        tmp_path,
        unique_channel("flt"),
        emulator_yaml={"faults": {"drive_fault": True, "onset": 2.05}},
    )
    done = run_cli(
        "run", str(config), "--duration", "6", "--out", str(tmp_path / "runs"), timeout=60
    )
    assert done.returncode == 1, done.stderr
    (run_dir,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    run = json.loads((run_dir / "run.json").read_text())
    fault = run["fault"]
    assert run["reason"] == "fault" and fault["code"] == "drive_fault", fault
    assert fault["bits"] is not None and fault["bits"] & PME1RFault.AMPLIFIER_FAULT, fault
    # t_s is loop time, the onset the emulator's: the loop starts when the drive enabled
    emulator_t = run["emulator"]["enabled_at"] + fault["t_s"]
    assert emulator_t >= 2.0 and fault["t_s"] <= 2.5 and "0x4" in fault["message"]
    assert "drive_fault" in done.stderr and (run_dir / "identified.yaml").is_file()
    assert run["emulator"]["faults"] & PME1RFault.AMPLIFIER_FAULT
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- the drive is slow to confirm an enable -----------------------------------------------------------
ENABLE_DELAY_S = 1.5  # the emulated drive's start-up (timing.enable_delay): beyond the 1 s default
WIDE_S = 30.0  # s, a time-out that is not the subject of its test


@pytest.mark.parametrize("activate_timeout_s", [0.3, ENABLE_DELAY_S + WIDE_S])
def test_activate_waits_for_the_confirmation_up_to_its_timeout(activate_timeout_s: float) -> None:
    """The drive confirms ``enable_delay`` s after the request: never earlier; a time-out wider than
    that activates, a shorter one fails no earlier than it, naming the run config's field, and
    leaves the drive disabled (the disable cancels the pending enable)."""
    channel = unique_channel("act")
    with emulator_on(
        channel, timing={"watchdog_timeout": TOLERANT_WATCHDOG_S, "enable_delay": ENABLE_DELAY_S}
    ) as emulator:
        drive = PME1RDrive(
            {"interface": "virtual", "channel": channel}, activate_timeout=activate_timeout_s
        )
        drive.configure()
        try:
            wait_until(lambda: drive.read().feedback, WIDE_S, what="feedback")
            requested = time.monotonic()
            if activate_timeout_s > ENABLE_DELAY_S:
                drive.activate()
                assert (
                    drive.state is Lifecycle.ACTIVE
                    and time.monotonic() - requested >= ENABLE_DELAY_S
                )
                return
            with pytest.raises(
                DriveError, match=r"no confirmation within 0\.3 s .*drive\.activate_timeout_s"
            ):
                drive.activate()
            assert (
                time.monotonic() - requested >= activate_timeout_s
                and drive.state is Lifecycle.INACTIVE
            )
            samples = (
                emulator.stats.samples
            )  # then more than the delay's worth of samples: never enabled
            wait_until(
                lambda: emulator.stats.samples > samples + 2 * ENABLE_DELAY_S / drive.sample_period,
                WIDE_S,
                what="samples beyond the enable delay",
            )
            assert emulator.stats.enabled is False and emulator.stats.faults == 0
        finally:
            drive.close()


@pytest.mark.parametrize("activate_timeout_s", [0.3, ENABLE_DELAY_S + WIDE_S])
def test_the_run_configs_activate_timeout_reaches_the_driver(
    tmp_path: Path, activate_timeout_s: float
) -> None:
    """``drive.activate_timeout_s`` end to end: a drive that confirms after 1.5 s (beyond the
    1 s default) runs with a wider one; a shorter one stops the run with the field named, exit 1."""
    config = demo_config(
        tmp_path,
        unique_channel("act"),
        drive={"activate_timeout_s": activate_timeout_s},
        emulator_yaml={"timing": {"enable_delay": ENABLE_DELAY_S}},
    )
    done = run_cli(
        "run", str(config), "--duration", "2", "--out", str(tmp_path / "runs"), timeout=120
    )
    (run_dir,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    run = json.loads((run_dir / "run.json").read_text())
    if activate_timeout_s > ENABLE_DELAY_S:
        assert done.returncode == 0 and run["reason"] == "completed", done.stderr
    else:
        assert done.returncode == 1 and run["reason"] == "fault", done.stderr
        assert (
            "no confirmation within 0.3 s" in run["fault"]["message"]
            and "drive.activate_timeout_s" in done.stderr
        )
        assert run["loop"]["ticks"] == 0 and run["emulator"]["enabled"] is False
    assert_motor_safe(run["emulator"], MAX_COMMAND)


# --- CAN send fails ---------------------------------------------------------------------------------
class FailingBus(VirtualBus):
    """A virtual bus whose ``send`` raises ``can.CanOperationError`` for the command frames whose
    index (0 = the first command frame, activation's included) ``fails(index)`` picks."""

    def __init__(self, fails: Any, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.fails = fails
        self.commands = 0
        self.failed = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == COMMAND_ID and not msg.is_extended_id:
            index, self.commands = self.commands, self.commands + 1
            if self.fails(index):
                self.failed += 1
                raise can.CanOperationError("Failed to transmit: transmit buffer full (injected)")
        elif self.fails(self.commands):  # a bus that refuses commands refuses the disable too
            self.failed += 1
            raise can.CanOperationError("Failed to transmit: transmit buffer full (injected)")
        super().send(msg, timeout)


@pytest.fixture
def failing_bus(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[list[Any], list[FailingBus]]]:
    """``(schedule, opened)``: the drive's bus is a :class:`FailingBus` failing by ``schedule[0]``
    (append it before the run); ``opened`` holds the buses the drive opened."""
    opened: list[FailingBus] = []
    schedule: list[Any] = []

    def open_failing(config: dict[str, Any]) -> can.BusABC:
        kwargs = {k: v for k, v in config.items() if k not in ("interface", "ignore_config")}
        bus = FailingBus(schedule[0], **kwargs)
        opened.append(bus)
        return bus

    monkeypatch.setattr(drivers.base, "open_bus", open_failing)  # where the drive looks it up
    yield schedule, opened


def _service_run(tmp_path: Path, duration: float) -> tuple[RunOutcome, dict[str, Any]]:
    config = load_config(demo_config(tmp_path, unique_channel("flt")), RunConfig)
    outcome = Service(config, duration_s=duration, out_dir=tmp_path / "runs").run()
    assert outcome.run_dir is not None
    return outcome, json.loads((outcome.run_dir / "run.json").read_text())


def test_isolated_send_failures_are_counted_and_the_run_goes_on(
    tmp_path: Path, failing_bus: Any
) -> None:
    """Five failed command sends, at most 2 in a row (below safety.max_send_failures = 3): each is
    counted, the run completes, the drive never noticed (its watchdog is 0.5 s)."""
    schedule, opened = failing_bus
    failing = {200, 201, 250, 300, 301}
    schedule.append(lambda index: index in failing)
    outcome, run = _service_run(tmp_path, 5)
    assert outcome.exit_code == 0 and run["reason"] == "completed", run["fault"]
    assert opened[0].failed == 5 and run["commands"]["send_failures"] == 5
    assert run["loop"]["ticks"] == 500 and run["commands"]["sent"] == run["loop"]["ticks_run"] - 5
    assert run["emulator"]["watchdog_trips"] == 0
    assert_motor_safe(run["emulator"], MAX_COMMAND)


def test_max_send_failures_in_a_row_stop_the_run_and_the_zero_still_goes_out(
    tmp_path: Path, failing_bus: Any
) -> None:
    """Three command sends in a row fail (a transmit queue full for 30 ms): the third stops the run
    with send_failed, exit 1; the queue has drained by the stop, so deactivate's zero and disable
    reach the drive."""
    schedule, opened = failing_bus
    schedule.append(lambda index: 200 <= index < 200 + MAX_SEND_FAILURES)
    outcome, run = _service_run(tmp_path, 6)
    assert outcome.exit_code == 1 and run["reason"] == "fault"
    fault = run["fault"]
    assert fault["code"] == "send_failed" and "CanOperationError" in fault["message"], fault
    assert run["commands"]["send_failures"] == MAX_SEND_FAILURES == opened[0].failed
    # command frame 200 goes out about 200 ticks into the loop (one command a tick run; deadlines a
    # loaded machine slept through add loop time, not commands)
    loop = run["loop"]
    assert 190 <= loop["ticks_run"] <= 205, loop
    assert fault["t_s"] == pytest.approx((loop["ticks"] - 1) * loop["period_s"], abs=1e-9), loop
    assert not any("deactivate" in warning for warning in run["warnings"])
    assert_motor_safe(run["emulator"], MAX_COMMAND)


def test_a_bus_that_stays_down_leaves_the_motor_to_the_drives_watchdog(
    tmp_path: Path, failing_bus: Any
) -> None:
    """From command frame 200 every send fails, deactivate's too (twice: it retries once): the run
    stops after 3 failures with send_failed and a warning that the zero could not go out; the
    drive's own watchdog zeroes and disables the motor (WATCHDOG_EXPIRED). The last command the
    drive received is then the last one that went out, not zero: what a real drive does, and why
    assert_motor_safe's last-command check does not apply here."""
    schedule, opened = failing_bus
    schedule.append(lambda index: index >= 200)
    outcome, run = _service_run(tmp_path, 6)
    assert outcome.exit_code == 1 and run["fault"]["code"] == "send_failed", run["fault"]
    assert run["commands"]["send_failures"] == MAX_SEND_FAILURES
    assert opened[0].failed == MAX_SEND_FAILURES + 2 * 2  # and deactivate's zero and disable, twice
    assert any("deactivate" in warning and "watchdog" in warning for warning in run["warnings"])
    emulator = run["emulator"]
    assert emulator["watchdog_trips"] == 1 and emulator["faults"] & PME1RFault.WATCHDOG_EXPIRED
    assert emulator["enabled"] is False and emulator["applied_input"] == 0.0
    assert emulator["commands_flagged"] == 0 and emulator["max_abs_command"] <= MAX_COMMAND
