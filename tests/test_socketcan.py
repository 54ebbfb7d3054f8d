"""Over a real kernel vcan0 with python-can's socketcan interface: ``pieso-sim`` as its own process,
the PME1R and ODrive drivers, the kernel's receive filters, receive timestamps, error frames, a
full transmit queue and a downed interface, ``pieso-hil run`` and ``replay``.

Marked ``socketcan``; each skips itself where vcan0 is absent (``make test`` here). Natively:
``sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0``, then
``.venv/bin/python -m pytest -m socketcan tests``; without kernel CAN, ``tools/vcan-lane`` runs them
in a QEMU guest (README, "Real SocketCAN"). Tests that change the interface (qdisc, link state) need root.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from drivers.base import Lifecycle, ReadResult
from drivers.bus import open_bus
from drivers.errors import BusError, CommandRefused
from drivers.frame_link import host_time
from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import AxisState, ODriveError
from drivers.pme1r import PME1RCodec, PME1RDrive, PME1RFault, PME1RState, PME1RStatus
from sim.emulator import ControlCodec
from tests.conftest import CONFIGS, REPO
from tests.emulator_helpers import wait_until
from tests.socketcan_helpers import (
    BIN,
    CHANNEL,
    GUEST_ACTIVATE_TIMEOUT_S,
    GUEST_PERIOD_S,
    GUEST_RATE_HZ,
    GUEST_RUN_TEST_TIMEOUT_S,
    GUEST_WATCHDOG_S,
    START_TIMEOUT,
    SimProcess,
    guest_emulator_config,
    guest_run_configs,
    have_vcan,
    ip_link,
    pieso_hil,
    readable,
    run_folder,
    sim_process,
    sim_status,
    transmit_queue_full,
    vcan_bus,
)

#: tools/vcan-lane sets PIESO_REQUIRE_VCAN=1: there a missing vcan0 fails these tests, never skips them
needs_vcan = pytest.mark.skipif(
    not have_vcan() and not os.environ.get("PIESO_REQUIRE_VCAN"),
    reason=f"no SocketCAN {CHANNEL} (kernel without CAN or interface absent)",
)
socketcan = [pytest.mark.socketcan, needs_vcan]

DOC = REPO / "README.md"
SIM_CONFIG = CONFIGS / "emulator" / "pme1r_vcan.yaml"
RUN_CONFIG = CONFIGS / "pme1r_vcan.yaml"
FEEDBACK, HEARTBEAT = 0x181, 0x701  # node 1
TICK = GUEST_PERIOD_S  # s, the host's command period in the driver tests (the drive's period)
#: once pieso-sim printed "started", its frames flow within seconds, even in a slowed guest; every
#: wait for an event that is not the subject of its test gets this much
FEEDBACK_TIMEOUT = WAIT = START_TIMEOUT
#: s, how long the timestamp tests let feedback queue in the socket before one drain: 20 periods
HOLD = 20 * GUEST_PERIOD_S
MAX_SEND_FAILURES = 3  # the default of safety.max_send_failures


def shipped_bus() -> dict[str, Any]:
    """The ``bus`` section of configs/pme1r_vcan.yaml (socketcan, vcan0, the drive's kernel filters)."""
    return dict(yaml.safe_load(RUN_CONFIG.read_text())["bus"])


def feed(
    drive: Any, u: float | None, until: Callable[[ReadResult], Any], timeout: float, what: str
) -> Any:
    """Every ``TICK``: read, then command ``u`` (None: read only), until ``until(result)`` is truthy.

    The time-out's message names ``what`` and the drive's state and newest heartbeat.
    """
    deadline = time.monotonic() + timeout
    next_tick = time.monotonic()
    while True:
        result = drive.read()
        found = until(result)
        if found:
            return found
        if time.monotonic() > deadline:
            raise AssertionError(
                f"timed out after {timeout} s waiting for {what} (drive {drive.state.name}, heartbeat {drive.heartbeat})"
            )
        if u is not None:
            drive.command(u)
        next_tick += TICK
        time.sleep(
            max(0.0, next_tick - time.monotonic())
        )  # the host's tick period, not synchronisation


def activate(drive: Any) -> None:
    """Configure (if needed), wait for feedback, clear faults a previous test latched, activate."""
    if drive.state is Lifecycle.UNCONFIGURED:
        drive.configure()
    feed(
        drive,
        None,
        lambda r: r.feedback is not None and drive.heartbeat is not None,
        FEEDBACK_TIMEOUT,
        "feedback and a heartbeat",
    )
    if drive.heartbeat["Faults"] if "Faults" in drive.heartbeat else drive.heartbeat["Axis_Error"]:
        drive.clear_faults()
        feed(
            drive,
            None,
            lambda r: drive.heartbeat is not None and r.drive_fault == 0,
            WAIT,
            "faults cleared",
        )
    drive.activate()
    assert drive.state is Lifecycle.ACTIVE


# --- the PME1R driver against pieso-sim --config configs/emulator/pme1r_vcan.yaml ------------


@pytest.fixture(scope="class")
def pme1r_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    """The shipped emulator config as its own process for the whole class, at the guest's rate,
    watchdog and physics substep: a stall of the guest (Python runs 20 to 60 times slower there)
    outlasted the shipped 100 ms, then 1 s, between two commands of a test not about the watchdog."""
    folder = tmp_path_factory.mktemp("sim")
    config = guest_emulator_config(folder, "pme1r_vcan.yaml")
    with sim_process(config, folder / "pieso-sim.log") as sim:
        yield sim
    assert sim.returncode == 0 and sim.stats["commands_flagged"] == 0, sim.stats


@pytest.fixture
def drive(pme1r_sim: SimProcess) -> Iterator[PME1RDrive]:
    """A PME1R driver on node 1 with the shipped bus config (kernel filters 0x181, 0x701)."""
    drive = PME1RDrive(
        shipped_bus(),
        node_id=1,
        sample_period=GUEST_PERIOD_S,
        activate_timeout=GUEST_ACTIVATE_TIMEOUT_S,
    )
    frames: list[can.Message] = []
    drive.frame_tap = frames.append
    drive.tapped = frames  # type: ignore[attr-defined]
    yield drive
    drive.close()


@pytest.fixture
def wire() -> Iterator[can.BusABC]:
    """An unfiltered socketcan bus on vcan0 (sees every frame, sends the test's own)."""
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    yield bus
    bus.shutdown()


@pytest.mark.socketcan
@needs_vcan
def test_a_filtered_bus_never_returns_a_frame_from_before_its_filters(
    wire: can.BusABC, monkeypatch: pytest.MonkeyPatch
) -> None:
    """python-can binds the socket, then sets the kernel filters: a frame of another id that arrives
    in between is queued unfiltered. Here one is sent, deterministically, in that gap; open_bus
    drops it, so the bus's first frame is one its filters pass."""
    from can.interfaces.socketcan.socketcan import SocketcanBus

    set_kernel_filters = SocketcanBus._apply_filters

    def a_frame_in_the_gap(bus: SocketcanBus, filters: Any) -> None:
        wire.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"gap"))
        assert readable(bus.fileno(), START_TIMEOUT), (
            "the frame sent before the filters never arrived"
        )
        set_kernel_filters(bus, filters)

    monkeypatch.setattr(SocketcanBus, "_apply_filters", a_frame_in_the_gap)
    with open_bus(
        vcan_bus(can_filters=[{"can_id": 0x456, "can_mask": 0x7FF, "extended": False}])
    ) as filtered:
        monkeypatch.undo()
        wire.send(can.Message(arbitration_id=0x456, is_extended_id=False, data=b"after"))
        first = wait_until(
            lambda: filtered.recv(0.2), START_TIMEOUT, what="the frame its filters pass"
        )
        assert first.arbitration_id == 0x456 and bytes(first.data) == b"after"


@pytest.mark.socketcan
@needs_vcan
class TestPME1ROverVcan:
    def test_lifecycle_feedback_and_commands(self, drive: PME1RDrive) -> None:
        with pytest.raises(CommandRefused):
            drive.command(0.5)  # UNCONFIGURED
        drive.configure()
        assert drive.state is Lifecycle.INACTIVE
        with pytest.raises(CommandRefused):
            drive.command(0.5)  # INACTIVE: feedback readable, no motion
        first = feed(drive, None, lambda r: r.feedback, FEEDBACK_TIMEOUT, "feedback")
        activate(drive)
        totals = {"new": 0, "lost": 0, "repeated": 0, "rejected": 0}
        seen = {"newest": first}

        def moving(result: ReadResult) -> bool:
            for key in totals:
                totals[key] += getattr(
                    result, f"{key}_samples" if key != "rejected" else "rejected_frames"
                )
            if result.feedback is not None:
                seen["newest"] = result.feedback
            hb = drive.heartbeat
            return bool(
                result.feedback
                and result.feedback.velocity > 5.0
                and hb
                and hb["AppliedVoltage"] == pytest.approx(1.0)
            )

        feed(drive, 1.0, moving, WAIT, "velocity > 5 rad/s at 1 V applied")
        assert drive.last_command == 1.0
        newest = seen["newest"]  # the next read may well find nothing new yet
        assert newest.counter > first.counter and newest.position > first.position
        assert (
            totals["new"] > 0
            and totals["repeated"] == 0
            and totals["rejected"] == 0
            and totals["lost"] == 0
        )
        assert drive.deactivate() is True and drive.state is Lifecycle.INACTIVE
        feed(
            drive,
            None,
            lambda r: (
                drive.heartbeat["State"] == PME1RState.DISABLED
                and drive.heartbeat["AppliedVoltage"] == 0.0
                and drive.heartbeat["Faults"] == 0
            ),
            WAIT,
            "the heartbeat reporting DISABLED at 0 V",
        )
        drive.close()
        assert drive.state is Lifecycle.CLOSED

    def test_kernel_filters_deliver_only_the_drives_ids(
        self, drive: PME1RDrive, wire: can.BusABC
    ) -> None:
        # a bus filtered for node 5, which nobody serves: node 1's traffic and 300 frames of near
        # ids never make its socket readable, so python-can never sees them
        node5 = open_bus(
            vcan_bus(
                can_filters=[
                    {"can_id": 0x185, "can_mask": 0x7FF, "extended": False},
                    {"can_id": 0x705, "can_mask": 0x7FF, "extended": False},
                ]
            )
        )
        try:
            others = [
                0x184,
                0x186,
                0x105,
                0x385,
                0x705 | 0x800,
            ]  # the last is 0x705 with an 11-bit overflow
            for i in range(300):
                arbitration_id = others[i % len(others)]
                wire.send(
                    can.Message(
                        arbitration_id=arbitration_id,
                        is_extended_id=arbitration_id > 0x7FF,
                        data=bytes(8),
                    )
                )
            assert (
                wait_until(
                    lambda: wire.recv(0.5), START_TIMEOUT, what="node 1's frames on the wire"
                ).arbitration_id
                != 0x185
            )
            assert not readable(node5.fileno(), 1.0), (
                "a frame of another id reached the filtered socket"
            )
            wire.send(can.Message(arbitration_id=0x185, is_extended_id=False, data=bytes(8)))
            assert readable(node5.fileno(), WAIT)
            received = node5.recv(0.0)
            assert (
                received is not None
                and received.arbitration_id == 0x185
                and node5.recv(0.5) is None
            )
        finally:
            node5.shutdown()
        # the driver's own filters: while others flood, it receives only 0x181 and 0x701
        drive.configure()
        seen_on_wire: set[int] = set()
        flood = [0x182, 0x201, 0x061, 0x700]

        def enough(result: ReadResult) -> bool:
            wire.send(
                can.Message(
                    arbitration_id=flood[len(drive.tapped) % 4], is_extended_id=False, data=bytes(8)
                )
            )
            while (frame := wire.recv(0.0)) is not None:
                seen_on_wire.add(frame.arbitration_id)
            ids = {f.arbitration_id for f in drive.tapped}
            return {FEEDBACK, HEARTBEAT} <= ids and 0x1F5E1001 in seen_on_wire

        feed(
            drive,
            None,
            enough,
            FEEDBACK_TIMEOUT,
            "feedback, heartbeat and the emulator's SimStatus",
        )
        assert drive.frames_sent == 0  # configured only: every tapped frame was received
        assert {f.arbitration_id for f in drive.tapped} == {FEEDBACK, HEARTBEAT}
        assert not any(f.is_extended_id for f in drive.tapped)

    def test_kernel_receive_timestamps_are_the_sample_times_reception(
        self, drive: PME1RDrive
    ) -> None:
        drive.configure()
        feed(drive, None, lambda r: r.feedback, FEEDBACK_TIMEOUT, "feedback")
        drive.tapped.clear()
        held = time.monotonic()
        time.sleep(HOLD)  # the stimulus: frames wait in the socket for 20 periods before one drain
        drained_at = time.monotonic()
        result = drive.read()
        samples = list(result.samples)
        assert len(samples) >= 10 and result.lost_samples == 0  # at least half of the 20 sent
        received = [s.received_at for s in samples]
        # a drain-time stamp would give every sample the same time; the kernel's spreads them
        assert received == sorted(received) and held - HOLD < received[0] < drained_at - HOLD / 2
        assert received[-1] - received[0] > HOLD / 2
        stamps = [f.timestamp for f in drive.tapped if f.arbitration_id == FEEDBACK]
        assert len(stamps) == len(samples)
        for sample, stamp in zip(samples, stamps):  # host_time maps the kernel stamp, 1 ms of slack
            assert sample.received_at - received[0] == pytest.approx(stamp - stamps[0], abs=1e-3)
        assert host_time(drive.tapped[0], 100.0, drive.tapped[0].timestamp + 1.0) == pytest.approx(
            99.0
        )

    def test_error_frames_pass_the_filters_and_are_never_samples(
        self, drive: PME1RDrive, wire: can.BusABC
    ) -> None:
        activate(drive)
        feed(drive, 0.0, lambda r: r.new_samples, WAIT, "a sample")
        rejected = {"n": 0}
        for arbitration_id in (
            0x40,
            0x181,
            0x004,
        ):  # CAN_ERR_BUSOFF; an error class equal to the feedback id; CAN_ERR_CRTL
            wire.send(
                can.Message(
                    arbitration_id=arbitration_id,
                    is_error_frame=True,
                    is_extended_id=False,
                    dlc=8,
                    data=bytes(8),
                )
            )

        def three_error_frames(result: ReadResult) -> bool:
            rejected["n"] += result.rejected_frames
            return sum(f.is_error_frame for f in drive.tapped) == 3

        feed(drive, 0.0, three_error_frames, WAIT, "three error frames through the kernel filters")
        # the one whose class bits equal 0x181 is this drive's id: rejected, never decoded as a sample
        assert rejected["n"] == 1
        assert drive.state is Lifecycle.ACTIVE
        assert drive.deactivate() is True

    def test_full_transmit_queue_raises_bus_error_and_counts(self, drive: PME1RDrive) -> None:
        activate(drive)
        with transmit_queue_full():
            with pytest.raises(BusError, match="No buffer space available"):
                drive.command(0.2)
            # the drive stays ACTIVE: the caller counts failed sends (safety.max_send_failures)
            assert drive.state is Lifecycle.ACTIVE and drive.send_failures == 1
            assert drive.deactivate() is False  # never raises; the frames could not go out
        assert drive.state is Lifecycle.INACTIVE

    def test_drive_watchdog_trips_without_commands(
        self, drive: PME1RDrive, wire: can.BusABC
    ) -> None:
        activate(drive)
        feed(
            drive,
            0.3,
            lambda r: drive.heartbeat["AppliedVoltage"] == pytest.approx(0.3),
            WAIT,
            "0.3 V applied",
        )
        codec = ControlCodec()
        trips_before = wait_until(lambda: sim_status(wire, codec), START_TIMEOUT, what="SimStatus")[
            "WatchdogTrips"
        ]
        last_command_before = time.monotonic()
        drive.command(
            0.3
        )  # the last: the drive zeroes its input after its timeout and latches WATCHDOG_EXPIRED

        def tripped(result: ReadResult) -> Any:
            return next(
                (s for s in result.samples if s.status & PME1RStatus.WATCHDOG_TRIPPED), None
            )

        first_tripped = feed(
            drive, None, tripped, GUEST_WATCHDOG_S + WAIT, "a sample reporting the drive's watchdog"
        )
        # never earlier than the configured timeout after the last command (the emulator times the
        # command by its kernel receive stamp, the host the sample by its own; 1 ms of clock mapping)
        assert first_tripped.received_at - last_command_before >= GUEST_WATCHDOG_S - 1e-3
        assert (
            first_tripped.status & PME1RStatus.FAULT
            and not first_tripped.status & PME1RStatus.ENABLED
        )
        feed(drive, None, lambda r: drive.state is Lifecycle.FAULT, WAIT, "the drive's watchdog")
        feed(
            drive,
            None,
            lambda r: (
                drive.heartbeat["Faults"] & PME1RFault.WATCHDOG_EXPIRED
                and drive.heartbeat["AppliedVoltage"] == 0.0
            ),
            WAIT,
            "WATCHDOG_EXPIRED at 0 V",
        )
        with pytest.raises(CommandRefused):
            drive.command(0.3)
        status = wait_until(
            lambda: (s := sim_status(wire, codec)) and s["WatchdogTrips"] > trips_before and s,
            WAIT,
            what="a watchdog trip",
        )
        assert status["WatchdogTrips"] == trips_before + 1 and status["FlaggedCommands"] == 0
        drive.deactivate()
        activate(drive)  # clears the latched fault: the operator's deliberate act
        assert drive.deactivate() is True


def codec_name(drive: Any, frame: can.Message) -> str | None:
    """The DBC name of ``frame`` in ``drive``'s protocol, None if not one of its node's."""
    return drive.codec.name_of(frame)


@pytest.mark.socketcan
@needs_vcan
def test_interface_down_faults_the_drive_with_bus_error(tmp_path: Path) -> None:
    """``ip link set vcan0 down`` under an active drive: the next read raises BusError, FAULT."""
    with sim_process(
        guest_emulator_config(tmp_path, "pme1r_vcan.yaml"), tmp_path / "pieso-sim.log"
    ):
        drive = PME1RDrive(
            shipped_bus(),
            node_id=1,
            sample_period=GUEST_PERIOD_S,
            activate_timeout=GUEST_ACTIVATE_TIMEOUT_S,
        )
        try:
            activate(drive)
            feed(drive, 0.1, lambda r: r.new_samples, WAIT, "a sample")
            ip_link("down")
            try:
                with pytest.raises(BusError, match="Network is down"):
                    feed(drive, 0.1, lambda r: False, WAIT, "a bus error")
                assert drive.state is Lifecycle.FAULT
                with pytest.raises(CommandRefused):
                    drive.command(0.0)
                assert drive.deactivate() is False and drive.state is Lifecycle.INACTIVE
                assert "Network is down" in (drive.last_error or "")
            finally:
                ip_link("up")
        finally:
            drive.close()


# --- the ODrive personality and driver --------------------------------------------------------


@pytest.mark.socketcan
@needs_vcan
def test_odrive_lifecycle_kernel_timestamps_and_watchdog(tmp_path: Path) -> None:
    config = guest_emulator_config(tmp_path, "odrive.yaml")
    node = yaml.safe_load(config.read_text())["node_id"]
    with sim_process(config, tmp_path / "pieso-sim.log") as sim:
        assert sim.started["protocol"] == "odrive"
        drive = ODriveDrive(
            vcan_bus(can_filters=[{"can_id": node << 5, "can_mask": 0x7E0, "extended": False}]),
            node_id=node,
            input_limit=0.5,
            sample_period=GUEST_PERIOD_S,
            activate_timeout=GUEST_ACTIVATE_TIMEOUT_S,
        )
        frames: list[can.Message] = []
        drive.frame_tap = frames.append
        try:
            drive.configure()
            feed(drive, None, lambda r: r.feedback, FEEDBACK_TIMEOUT, "encoder estimates")
            # no counter on ODrive: the sample time is the kernel's receive stamp
            time.sleep(
                HOLD
            )  # the stimulus: frames wait in the socket for 20 periods before one drain
            result = drive.read()
            times = [s.sample_time for s in result.samples]
            # each sample's own frame (by its stamp): the newest estimates frame may still wait
            # for its cycle's Get_Torques, so the tap's last frames need not be the samples'
            tapped = {
                round(f.timestamp, 6)
                for f in frames
                if codec_name(drive, f) == "Get_Encoder_Estimates"
            }
            stamps = [s.stamp for s in result.samples]
            assert all(stamp in tapped for stamp in stamps), (stamps, sorted(tapped)[-len(times) :])
            # a drain-time stamp would give every sample one time (then "repeated"); the kernel's spreads
            # them. Lost samples are estimated from reception gaps: the guest's emulator sends late
            # samples in bursts, so they are not asserted here.
            assert len(times) >= 10 and result.repeated_samples == 0
            assert times == sorted(times) and times[-1] - times[0] > HOLD / 2
            for sample_time, stamp in zip(times, stamps):
                assert sample_time - times[0] == pytest.approx(stamp - stamps[0], abs=1e-3)
            activate(drive)
            assert drive.heartbeat["Axis_State"] == AxisState.CLOSED_LOOP_CONTROL
            feed(
                drive,
                0.05,
                lambda r: r.feedback and r.feedback.velocity > 2.0,
                WAIT,
                "velocity > 2 rad/s at 0.05 Nm",
            )
            assert all(
                f.arbitration_id >> 5 == node for f in frames
            )  # the kernel filter, sent and received
            last_command_before = time.time()  # the kernel stamps frames on the wall clock
            drive.command(0.05)  # the last
            feed(
                drive,
                None,
                lambda r: drive.state is Lifecycle.FAULT,
                GUEST_WATCHDOG_S + WAIT,
                "ODrive's watchdog",
            )
            assert drive.heartbeat["Axis_Error"] & ODriveError.WATCHDOG_TIMER_EXPIRED
            tripped = [
                f
                for f in frames
                if codec_name(drive, f) == "Heartbeat"
                and drive.codec.decode(f)[1]["Axis_Error"] & ODriveError.WATCHDOG_TIMER_EXPIRED
            ]
            # never earlier than the configured timeout after the last command
            assert tripped and tripped[0].timestamp - last_command_before >= GUEST_WATCHDOG_S - 1e-3
            assert drive.heartbeat["Axis_State"] == AxisState.IDLE
            drive.deactivate()
        finally:
            drive.close()
    assert sim.returncode == 0
    assert sim.stats["watchdog_trips"] == 1 and sim.stats["commands_flagged"] == 0
    assert sim.stats["last_command"] == 0.0 and sim.stats["enabled"] is False


# --- pieso-hil run against pieso-sim, then replay ----------------------------------------------


@pytest.mark.socketcan
@needs_vcan
@pytest.mark.timeout(GUEST_RUN_TEST_TIMEOUT_S)
def test_run_against_the_emulator_process_then_replay_its_log(tmp_path: Path) -> None:
    """The two-terminal recipe of the README at the guest's rate, then ``replay`` of can.log."""
    sim_config, run_config = guest_run_configs(tmp_path)
    duration = 10.0
    with sim_process(sim_config, tmp_path / "pieso-sim.log") as sim:
        done = pieso_hil(
            "run", str(run_config), "--duration", str(duration), "--out", str(tmp_path / "runs")
        )
    assert done.returncode == 0, done.stdout + done.stderr
    folder = run_folder(tmp_path / "runs")
    log = (folder / "can.log").read_text().splitlines()
    commands_logged = sum(1 for line in log if f" {CHANNEL} 201#" in line)
    run = json.loads((folder / "run.json").read_text())
    identified = yaml.safe_load((folder / "identified.yaml").read_text())
    ticks = int(duration * run["loop"]["rate_hz"])
    assert run["reason"] == "completed" and run["fault"] is None
    assert (
        run["loop"]["ticks"] == ticks
        and run["loop"]["ticks_run"] + run["loop"]["missed_deadlines"] == ticks
    )
    samples = run["samples"]
    assert (
        samples["lost"] == 0
        and samples["repeated"] == 0
        and samples["rejected"] == 0
        and samples["non_positive_dt"] == 0
    )
    assert samples["processed"] >= 0.9 * ticks
    assert run["commands"]["send_failures"] == 0 and run["commands"]["non_finite"] == 0
    assert set(identified["parameters"]) == {"b", "d", "q"}
    # the emulator process: every command arrived, in order, none flagged; left disabled at zero
    stats = sim.stats
    assert sim.returncode == 0
    assert (
        stats["last_command"] == 0.0 and stats["enabled"] is False and stats["applied_input"] == 0.0
    )
    assert (
        stats["commands_flagged"] == 0
        and stats["watchdog_trips"] == 0
        and stats["command_sequence_gaps"] == 0
    )
    assert commands_logged == stats["commands_received"] >= run["commands"]["sent"]
    assert {m.group(1) for line in log if (m := re.search(rf" {CHANNEL} ([0-9A-F]+)#", line))} == {
        "181",
        "701",
        "201",
        "061",
    }
    assert run["sinks"]["can_log"]["dropped"] == 0

    replayed = pieso_hil("replay", str(folder / "can.log"), "--out", str(tmp_path / "replay"))
    assert replayed.returncode == 0, replayed.stdout + replayed.stderr
    replay_folder = run_folder(tmp_path / "replay")
    assert replay_folder.name.endswith("-replay")
    again = yaml.safe_load((replay_folder / "identified.yaml").read_text())
    for name, entry in identified["parameters"].items():  # the log reproduces the run's estimates
        assert again["parameters"][name]["value"] == pytest.approx(
            entry["value"], rel=1e-9, abs=1e-12
        )


@pytest.mark.socketcan
@needs_vcan
@pytest.mark.timeout(GUEST_RUN_TEST_TIMEOUT_S)
def test_run_stops_after_max_send_failures_on_a_full_transmit_queue(tmp_path: Path) -> None:
    """Every send fails (ENOBUFS) mid-run: counted, stopped after ``safety.max_send_failures``, exit 1,
    results written; the drive's own watchdog zeroes the motor (the host's zero cannot go out)."""
    sim_config, run_config = guest_run_configs(tmp_path, max_send_failures=MAX_SEND_FAILURES)
    command_id = PME1RCodec(1).frame_id("PME1R_Command")
    with (
        sim_process(sim_config, tmp_path / "pieso-sim.log") as sim,
        open_bus(
            vcan_bus(can_filters=[{"can_id": command_id, "can_mask": 0x7FF, "extended": False}])
        ) as commands,
    ):
        process = subprocess.Popen(
            [
                str(BIN / "pieso-hil"),
                "run",
                str(run_config),
                "--duration",
                "120",
                "--out",
                str(tmp_path / "runs"),
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            # 25 of the run's commands on the wire: waited for on the bus (blocking receives), not
            # by polling a file, which on the guest's one CPU starved the drive and the service
            counted = {"commands": 0}

            def running() -> bool:
                frame = commands.recv(0.5)
                if (
                    frame is not None
                    and not frame.is_error_frame
                    and frame.arbitration_id == command_id
                ):
                    counted["commands"] += 1
                return counted["commands"] >= 25 or process.poll() is not None

            wait_until(running, 3 * START_TIMEOUT, poll=0.0, what="25 commands of the run")
            assert process.poll() is None, process.communicate()
            with transmit_queue_full():
                out, err = process.communicate(timeout=3 * START_TIMEOUT)
            with open_bus(
                vcan_bus(can_filters=[{"can_id": HEARTBEAT, "can_mask": 0x7FF, "extended": False}])
            ) as heartbeats:
                codec = PME1RDrive(
                    bus=heartbeats
                ).codec  # the host is gone: wait for the drive's own watchdog

                def faulted() -> bool:  # error frames pass every filter: only the heartbeat is read
                    frame = heartbeats.recv(0.2)
                    return (
                        frame is not None
                        and codec.name_of(frame) == "PME1R_Heartbeat"
                        and codec.decode(frame)[1]["State"] == PME1RState.FAULT
                    )

                wait_until(faulted, GUEST_WATCHDOG_S + START_TIMEOUT, what="the drive's watchdog")
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    assert process.returncode == 1, out + err
    folder = run_folder(tmp_path / "runs")
    run = json.loads((folder / "run.json").read_text())
    assert (folder / "identified.yaml").is_file()
    # counted, and stopped when the count reaches safety.max_send_failures
    seen = f"{run['fault']} {run['loop']} {run['commands']}\nsim {sim.stats}\n{err}"
    assert run["reason"] == "fault" and run["fault"]["code"] == "send_failed", seen
    assert "No buffer space available" in run["fault"]["message"], seen
    assert run["commands"]["send_failures"] == MAX_SEND_FAILURES
    assert run["fault"]["code"] in err
    stats = sim.stats
    assert stats["enabled"] is False and stats["applied_input"] == 0.0
    assert stats["watchdog_trips"] == 1 and stats["faults"] & PME1RFault.WATCHDOG_EXPIRED
    assert stats["commands_flagged"] == 0


# --- the README recipe ("Real SocketCAN") ------------------------------------------------------


def test_the_documented_recipe_is_what_these_tests_run() -> None:
    """The README: the vcan0 commands, the native pytest line and the two-terminal recipe."""
    text = DOC.read_text()
    for line in (
        "sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0",
        ".venv/bin/python -m pytest -m socketcan tests",
        ".venv/bin/pieso-sim --config configs/emulator/pme1r_vcan.yaml",
        ".venv/bin/pieso-hil run configs/pme1r_vcan.yaml",
        "tools/vcan-lane",
    ):
        assert line in text, line
    assert (
        REPO / "configs/emulator/pme1r_vcan.yaml"
    ).resolve() == SIM_CONFIG.resolve() and RUN_CONFIG.is_file()
    assert shipped_bus()["interface"] == "socketcan" and shipped_bus()["channel"] == CHANNEL
    assert yaml.safe_load(SIM_CONFIG.read_text())["bus"] == {
        "interface": "socketcan",
        "channel": CHANNEL,
    }


# --- CiA 402: pieso-hil run against pieso-sim's CiA 402 personality, then replay -------------


def _cia402_guest_configs(tmp_path: Path) -> tuple[Path, Path]:
    """(emulator YAML, run YAML): configs/cia402_demo.yaml on vcan0 at :data:`GUEST_RATE_HZ`."""
    emulator = guest_emulator_config(tmp_path, "cia402.yaml")
    document = yaml.safe_load((CONFIGS / "cia402_demo.yaml").read_text())
    del document["emulator"]
    document["bus"] = vcan_bus()
    document["drive"].update(  # the SYNC period; the guest stalls its processes for seconds
        sample_period_s=GUEST_PERIOD_S, activate_timeout_s=GUEST_ACTIVATE_TIMEOUT_S
    )
    # the guest stalls its processes for seconds: the heartbeat is not this test's subject
    document["drive"]["cia402"]["heartbeat_timeout_s"] = GUEST_WATCHDOG_S
    document["loop"] = {"rate_hz": GUEST_RATE_HZ}
    document["safety"].update(
        feedback_timeout_ticks=round(GUEST_WATCHDOG_S * GUEST_RATE_HZ),
        first_feedback_timeout_s=20.0,
    )
    document["results"] = {"dir": str(tmp_path / "runs"), "periodic_s": 2.0}
    run = tmp_path / "run.yaml"
    run.write_text(yaml.safe_dump(document))
    return emulator, run


@pytest.mark.socketcan
@needs_vcan
@pytest.mark.timeout(GUEST_RUN_TEST_TIMEOUT_S)
def test_cia402_run_against_the_emulator_process_identifies_and_replays(tmp_path: Path) -> None:
    """CANopen over the kernel: configure by SDO, the host's SYNC, TPDOs with kernel stamps."""
    sim_config, run_config = _cia402_guest_configs(tmp_path)
    duration = 60.0
    with sim_process(sim_config, tmp_path / "pieso-sim.log") as sim:
        done = pieso_hil(
            "run", str(run_config), "--duration", str(duration), "--out", str(tmp_path / "runs")
        )
    assert done.returncode == 0, done.stdout + done.stderr
    folder = run_folder(tmp_path / "runs")
    run = json.loads((folder / "run.json").read_text())
    identified = yaml.safe_load((folder / "identified.yaml").read_text())
    ticks = int(duration * run["loop"]["rate_hz"])
    assert run["reason"] == "completed" and run["fault"] is None and run["loop"]["ticks"] == ticks
    samples = run["samples"]
    # counted in the drive's own stream: every set that came paired with its SYNC, none lost or
    # repeated; how many came is the slowed guest's speed (its emulator falls seconds behind the
    # host's SYNCs, the sets still in flight at the end are not counted), not this test's subject
    assert samples["rejected"] == samples["lost"] == samples["repeated"] == 0
    assert samples["processed"] >= 0.5 * ticks
    names = identified["parameter_names"]
    values = [identified["parameters"][n]["value"] for n in names]
    true = [1000.0, -1.54, 0.0]  # configs/emulator/cia402.yaml's rigid approximation in Nm
    error = sum((v - t) ** 2 for v, t in zip(values, true)) ** 0.5 / sum(t * t for t in true) ** 0.5
    print(
        f"cia402 over vcan0: {dict(zip(names, values))}, ||theta_tilde||/||theta|| = {error:.2%}, samples {samples}"
    )
    assert error <= 0.05
    stats = sim.stats
    assert sim.returncode == 0 and stats["enabled"] is False and stats["last_command"] == 0.0
    assert stats["commands_flagged"] == 0 and stats["watchdog_trips"] == 0 and stats["faults"] == 0
    log = (folder / "can.log").read_text().splitlines()
    ids = {m.group(1) for line in log if (m := re.search(rf" {CHANNEL} ([0-9A-F]+)#", line))}
    assert {"000", "080", "605", "585", "205", "185", "285", "705"} <= ids
    replayed = pieso_hil("replay", str(folder / "can.log"), "--out", str(tmp_path / "replay"))
    assert replayed.returncode == 0, replayed.stdout + replayed.stderr
    again = yaml.safe_load((run_folder(tmp_path / "replay") / "identified.yaml").read_text())
    for name, entry in identified["parameters"].items():  # the log reproduces the run's estimates
        assert again["parameters"][name]["value"] == entry["value"]
