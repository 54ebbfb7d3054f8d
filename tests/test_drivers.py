"""Drivers against the emulator on python-can's virtual bus: lifecycle, step response, refusals,
lost/repeated/rejected accounting, drive faults; and open_bus."""

from __future__ import annotations

import math
import statistics
import time

import can
import numpy as np
import pytest

from drivers.base import Lifecycle
from drivers.bus import open_bus
from drivers.errors import BusError, CommandRefused, DriveError
from drivers.frame_link import clock_pair, host_time
from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import AxisState, ODriveCodec, ODriveError
from drivers.pme1r import PME1RCodec, PME1RDrive, PME1RFault, PME1RRequest, SampleTracker
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel, wait_until

#: s, every wait for an event (and every activation) that is not the subject of its test: a loaded
#: machine stalls for seconds
WAIT = 30.0


def _bus(channel: str) -> dict[str, str]:
    return {"interface": "virtual", "channel": channel}


def _run_ticks(drive, seconds: float, u: float | None) -> list:
    """Command ``u`` (None: only read) every 10 ms for ``seconds``; returns the ReadResults."""
    results = []
    deadline = time.monotonic() + seconds
    next_tick = time.monotonic()
    while time.monotonic() < deadline:
        results.append(drive.read())
        if u is not None:
            drive.command(u)
        next_tick += 0.01
        time.sleep(
            max(0.0, next_tick - time.monotonic())
        )  # the host's tick period, not synchronisation
    return results


def test_open_bus_passes_python_can_arguments_and_names_bad_fields() -> None:
    channel = unique_channel()
    bus = open_bus(
        {
            "interface": "virtual",
            "channel": channel,
            "receive_own_messages": True,
            "can_filters": [{"can_id": 0x181, "can_mask": 0x7FF}],
        }
    )
    try:
        bus.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01"))
        bus.send(can.Message(arbitration_id=0x182, is_extended_id=False, data=b"\x02"))
        received = wait_until(lambda: bus.recv(0.1), WAIT, what="own message")
        assert (
            received.arbitration_id == 0x181 and bus.recv(0.05) is None
        )  # the filter dropped 0x182
    finally:
        bus.shutdown()
    with pytest.raises(BusError, match="bus.interface: required"):
        open_bus({"channel": "x"})
    with pytest.raises(BusError, match="bus.interface: unknown interface 'vcan'"):
        open_bus({"interface": "vcan"})
    with pytest.raises(DriveError, match="cannot open interface 'remote'"):
        open_bus({"interface": "remote", "channel": "127.0.0.1:9"})


def test_pme1r_lifecycle_step_response_and_deactivation() -> None:
    channel = unique_channel()
    codec = PME1RCodec(1)
    with emulator_on(channel, plant={"velocity_noise": 0.2}) as emulator, sniffer(channel) as wire:
        drive = PME1RDrive(_bus(channel), node_id=1, activate_timeout=WAIT)
        with pytest.raises(CommandRefused):
            drive.command(1.0)
        drive.configure()
        assert (
            drive.state is Lifecycle.INACTIVE
            and drive.input_unit == "V"
            and drive.sample_period == 0.01
        )
        wait_until(lambda: drive.read().feedback, WAIT, what="feedback while INACTIVE")
        with pytest.raises(CommandRefused):
            drive.command(1.0)
        drive.activate()
        assert drive.state is Lifecycle.ACTIVE and emulator.stats.enabled
        start = drive.read()
        sent_before = (
            emulator.stats.samples
        )  # after the drain: what the read below can see is newer
        results = _run_ticks(drive, 1.5, 4.0)
        sent = emulator.stats.samples - sent_before  # then a read finds every one of them queued
        results.append(drive.read())
        samples = [r.feedback for r in results if r.feedback is not None]
        # every sample the emulator sent meanwhile (a loaded machine sends fewer than 150 in 1.5 s,
        # late ones in bursts)
        assert (
            sent > 0
            and sum(r.new_samples for r in results) >= sent
            and sum(r.lost_samples for r in results) == 0
        )
        assert all(r.rejected_frames == 0 and r.repeated_samples == 0 for r in results)
        # The model says x2(t) = (b u + q) / -d (1 - e^(d t)) from rest; compare the samples past 0.3 s.
        # The step's start on the drive's clock is fitted (a loaded host's newest sample is older
        # than its send of the first command, by up to its stall): never before the sample read
        # before the first command, and the shape is the model's once it is placed.
        b, d, q = emulator.true_parameters
        t_read = (start.feedback or samples[0]).sample_time

        def errors(t0: float) -> list[float]:
            return [
                f.velocity - (b * 4.0 + q) / -d * (1 - math.exp(d * (f.sample_time - t0)))
                for f in samples
                if f.sample_time - t0 > 0.3
            ]

        shifts = np.arange(-0.02, 0.5, 0.001)
        t0 = t_read + min(
            shifts, key=lambda shift: float(np.mean(np.square(errors(t_read + shift))))
        )
        assert t0 >= t_read - 0.011  # one sample period of the link's start-up
        final = (b * 4.0 + q) / -d * (1 - math.exp(d * 1.2))
        assert abs(statistics.median(errors(t0))) < 0.05 * final
        assert samples[-1].velocity > samples[0].velocity + 30
        drain(wire)
        assert drive.deactivate() is True and drive.state is Lifecycle.INACTIVE
        frames = wait_until(
            lambda: [f for f in drain(wire) if f.arbitration_id in (0x201, 0x61)],
            WAIT,
            what="disable frames",
        )
        assert [codec.decode(f) for f in frames][:2] == [
            ("PME1R_Command", {"Voltage": 0.0, "Sequence": codec.decode(frames[0])[1]["Sequence"]}),
            ("PME1R_Control", {"Request": PME1RRequest.DISABLE}),
        ]
        wait_until(lambda: not emulator.stats.enabled, WAIT, what="the drive disabled")
        assert emulator.stats.last_command == 0.0
        for bad in (1.0, math.nan):
            with pytest.raises(CommandRefused):
                drive.command(bad)
        assert drive.deactivate() is True  # idempotent: zero and disable again
        wait_until(
            lambda: emulator.stats.commands_received == drive.frames_sent - 3,
            WAIT,
            what="all commands",
        )
        assert emulator.stats.last_command == 0.0  # control frames: ENABLE, DISABLE, DISABLE
        drive.close()
        assert drive.state is Lifecycle.CLOSED


def test_pme1r_refuses_non_finite_and_excessive_commands_without_sending() -> None:
    channel = unique_channel()
    with emulator_on(channel) as emulator:
        drive = PME1RDrive(_bus(channel), node_id=1, input_limit=6.0, activate_timeout=WAIT)
        drive.configure()
        drive.activate()
        drive.command(1.0)
        count = wait_until(
            lambda: emulator.stats.last_command == 1.0 and emulator.stats.commands_received,
            WAIT,
            what="a command",
        )
        for bad in (math.nan, math.inf, -math.inf, 6.5, -7.0, "x"):
            with pytest.raises(CommandRefused):
                drive.command(bad)  # type: ignore[arg-type]
        drive.command(-6.0)
        wait_until(lambda: emulator.stats.last_command == -6.0, WAIT, what="the valid command")
        assert (
            emulator.stats.commands_received == count + 1 and emulator.stats.commands_flagged == 0
        )
        drive.close()


def test_pme1r_counts_lost_repeated_and_rejected_samples() -> None:
    channel = unique_channel()
    faults = {
        "loss_probability": 0.1,
        "loss_burst": 2,
        "duplicate_probability": 0.1,
        "corrupt_probability": 0.05,
        "seed": 3,
    }
    with emulator_on(channel, realtime=False, faults=faults) as emulator:
        drive = PME1RDrive(_bus(channel), node_id=1, activate_timeout=WAIT)
        drive.configure()
        totals = {"new": 0, "lost": 0, "repeated": 0, "rejected": 0}
        for step in range(1, 301):
            emulator.advance_to(step * 0.01)
            result = drive.read()
            totals["new"] += result.new_samples
            totals["lost"] += result.lost_samples
            totals["repeated"] += result.repeated_samples
            totals["rejected"] += result.rejected_frames
        counts = emulator.stats.fault_counts
        # Feedback and heartbeats share the fault decisions; count feedback-side effects via totals.
        assert totals["new"] + totals["lost"] == pytest.approx(emulator.stats.samples, abs=2)
        assert totals["lost"] > 10 and totals["repeated"] > 5 and totals["rejected"] > 0
        assert (
            counts.dropped + counts.corrupted >= totals["lost"] - counts.corrupted
        )  # every gap has a cause
        drive.close()


def test_sample_tracker_spans_silences_longer_than_the_counter_range() -> None:
    tracker = SampleTracker(256, 0.01)
    assert tracker.accept(250, 100.0) == (True, 0)
    assert tracker.accept(251, 100.01) == (True, 0)
    assert tracker.accept(251, 100.011) == (False, 0)  # duplicate
    assert tracker.accept(249, 100.012) == (False, 0)  # older: out of order
    assert tracker.accept(3, 100.05) == (True, 7)  # wrapped 255 -> 0, 7 lost
    # 3.0 s of silence: 300 samples, more than the 8-bit counter spans; the stamps disambiguate.
    assert tracker.accept((3 + 300) % 256, 103.05) == (True, 299)
    assert tracker.extended == 250 + 1 + 8 + 300


def test_drive_fault_moves_the_lifecycle_to_fault_and_refuses_commands(
    caplog: pytest.LogCaptureFixture,
) -> None:
    channel = unique_channel()
    with emulator_on(channel) as emulator:
        drive = PME1RDrive(_bus(channel), node_id=1, activate_timeout=WAIT)
        drive.configure()
        drive.activate()
        emulator.set_fault("drive_fault", 1.0)
        wait_until(
            lambda: (
                (drive.command(0.0) if drive.state is Lifecycle.ACTIVE else None, drive.read())[
                    1
                ].drive_fault
            ),
            WAIT,
            what="heartbeat fault",
        )
        assert drive.state is Lifecycle.FAULT
        # several drives share a log: the warning names this one
        assert "pme1r node 1: drive left enabled state (faults" in caplog.text
        assert drive.read().drive_fault == PME1RFault.AMPLIFIER_FAULT
        with pytest.raises(CommandRefused, match="FAULT"):
            drive.command(1.0)
        assert drive.deactivate() and drive.state is Lifecycle.INACTIVE
        with pytest.raises(DriveError, match="faults 0x4"):
            drive.activate()
        emulator.set_fault("drive_fault", 0.0)
        drive.clear_faults()
        wait_until(lambda: drive.read().drive_fault == 0, WAIT, what="faults cleared")
        drive.activate()
        assert drive.state is Lifecycle.ACTIVE
        drive.close()


@pytest.mark.parametrize("shift", [100, -50])
def test_a_pme1r_whose_counter_starts_again_under_command_is_a_fault_that_says_so(
    caplog: pytest.LogCaptureFixture, shift: int
) -> None:
    """The drive's sample counter jumps ``shift`` samples while the host commands it (its
    firmware restarted): once RESTART_SAMPLES samples in a row tell it from corrupted frames, the
    drive is FAULT and says why (before: its feedback rejected or repeated until a watchdog)."""
    channel = unique_channel()
    with emulator_on(channel) as emulator:
        drive = PME1RDrive(_bus(channel), node_id=1, activate_timeout=WAIT)
        drive.configure()
        drive.activate()
        with emulator._lock:  # a restart of the firmware's counter: a one-off event, no knob
            emulator._sample_index += shift
        wait_until(
            lambda: (
                drive.command(0.0) if drive.state is Lifecycle.ACTIVE else None,
                drive.read(),
                drive.state is Lifecycle.FAULT,
            )[2],
            WAIT,
            what="the drive's fault",
        )
        assert drive.counter_restarts == 1
        assert drive.last_error == "the drive's sample counter started again (the drive restarted)"
        assert "pme1r node 1: the drive's sample counter started again" in caplog.text
        with pytest.raises(CommandRefused, match="FAULT"):
            drive.command(1.0)
        assert drive.deactivate() and drive.state is Lifecycle.INACTIVE
        drive.close()


def test_deactivate_on_a_dead_bus_reports_and_does_not_raise() -> None:
    channel = unique_channel()
    with emulator_on(channel):
        bus = can.Bus(interface="virtual", channel=channel)
        drive = PME1RDrive(bus=bus, node_id=1)
        drive.configure()
        drive.activate()
        bus.shutdown()
        with pytest.raises(BusError):
            drive.command(1.0)
        assert drive.state is Lifecycle.ACTIVE and drive.send_failures == 1  # the caller counts
        assert drive.deactivate() is False and drive.last_error
        drive.close()
        assert drive.state is Lifecycle.CLOSED


def test_odrive_end_to_end_on_the_emulator() -> None:
    channel = unique_channel()
    codec = ODriveCodec(3)
    with (
        emulator_on(
            channel, protocol="odrive", node_id=3, plant={"velocity_noise": 0.0}
        ) as emulator,
        sniffer(channel) as wire,
    ):
        # limits as the service sets them: ODrive's default vel_limit (2 turn/s) would clip 0.05 Nm
        # above 10.7 rad/s (its torque-mode limiter), and 0.2 Nm at 0.05 Nm/A is 4 A
        drive = ODriveDrive(
            _bus(channel),
            node_id=3,
            input_limit=0.2,
            velocity_limit=60.0,
            current_limit=4.0,
            activate_timeout=WAIT,
        )
        drive.configure()
        drive.activate()
        names = [codec.name_of(f) for f in drain(wire)]
        enable = [
            n
            for n in names
            if n in ("Set_Limits", "Set_Controller_Mode", "Set_Input_Torque", "Set_Axis_State")
        ]
        assert enable[:4] == [
            "Set_Limits",
            "Set_Controller_Mode",
            "Set_Input_Torque",
            "Set_Axis_State",
        ]
        personality = emulator._personality
        assert (personality.vel_limit, personality.current_lim) == (
            pytest.approx(60.0 / (2 * math.pi)),
            4.0,
        )
        assert drive.state is Lifecycle.ACTIVE and drive.input_unit == "Nm"
        results = _run_ticks(drive, 0.8, 0.05)
        samples = [r.feedback for r in results if r.feedback]
        b, d, q = emulator.true_parameters
        assert b == pytest.approx(1000.0)  # 1 / J, J = 1e-3 kg m^2
        t0 = samples[0].sample_time
        errors = [
            f.velocity
            - samples[0].velocity
            - (b * 0.05) / -d * (1 - math.exp(d * (f.sample_time - t0)))
            for f in samples[20:]
        ]
        assert abs(statistics.median(errors)) < 0.1 * b * 0.05 * 0.8
        # the estimates arrive in rev/s: the emulator's true velocity in rad/s must match
        assert samples[-1].velocity == pytest.approx(
            emulator.physics.state.motor_velocity, rel=0.05
        )
        # 0.6's Get_Torques pairs with its cycle's estimates: the sample's input is the torque the
        # drive reports it applied (here 0.05 Nm, unclipped with the limits set above)
        reported = [f.applied_input for f in samples]
        assert sum(r is not None for r in reported) >= 0.9 * len(reported)
        late = [r for r in reported[len(reported) // 2 :] if r is not None]
        assert late and all(r == pytest.approx(0.05, abs=1e-7) for r in late)
        drain(wire)
        assert drive.deactivate()
        frames = wait_until(
            lambda: [
                f for f in drain(wire) if codec.name_of(f) in ("Set_Input_Torque", "Set_Axis_State")
            ],
            WAIT,
            what="IDLE",
        )
        assert [codec.decode(f) for f in frames[:2]] == [
            ("Set_Input_Torque", {"Input_Torque": 0.0}),
            ("Set_Axis_State", {"Axis_Requested_State": AxisState.IDLE}),
        ]
        wait_until(lambda: not emulator.stats.enabled, WAIT, what="IDLE")
        with pytest.raises(CommandRefused):
            drive.command(0.01)
        drive.close()


def test_odrive_watchdog_error_in_heartbeat_faults_the_drive() -> None:
    channel = unique_channel()
    with emulator_on(channel, protocol="odrive", node_id=5, tolerant=False) as emulator:
        drive = ODriveDrive(_bus(channel), node_id=5, input_limit=0.2, activate_timeout=WAIT)
        drive.configure()
        drive.activate()
        drive.command(0.01)  # then no more torque: ODrive's watchdog expires
        result = wait_until(lambda: drive.read().drive_fault, WAIT, what="the watchdog error")
        assert result & ODriveError.WATCHDOG_TIMER_EXPIRED and drive.state is Lifecycle.FAULT
        assert emulator.stats.watchdog_trips == 1 and emulator.stats.applied_input == 0.0
        drive.close()


def test_odrive_lost_samples_are_estimated_from_the_period_not_gap_by_gap() -> None:
    """ODrive's estimates carry no counter: jitter beyond half a period costs one phantom loss in
    all, and a real gap advances the counter over the samples it lost (the observer's dt spans it)."""
    import numpy as np

    codec = ODriveCodec(3)
    bus = can.Bus(interface="virtual", channel=unique_channel("odrive-lost"))
    drive = ODriveDrive(bus=bus, node_id=3, input_limit=0.5, sample_period=0.01)
    frame = codec.encode("Get_Encoder_Estimates", {"Pos_Estimate": 0.0, "Vel_Estimate": 0.0})
    jitter = np.random.default_rng(7).uniform(0.0, 0.008, size=400)  # up to 0.8 periods late
    due = np.arange(400) * 0.01
    lost_at = {100, 101, 102, 250}  # four samples never arrive
    for k in range(400):
        if k not in lost_at:
            drive.ingest(frame, 1000.0 + due[k] + jitter[k])
    samples = drive.take_samples()
    counters = [s.counter for s in samples]
    assert all(b > a for a, b in zip(counters, counters[1:]))
    lost = drive._take_result().lost_samples
    assert 4 <= lost <= 5  # the four, and at most one phantom from the jitter
    gap = counters[100] - counters[99]
    assert gap == 4  # sample 103 follows sample 99: three lost between
    bus.shutdown()


def test_clock_pair_reads_both_clocks_at_one_instant_and_host_time_maps_stamps_with_it() -> None:
    before = time.monotonic()
    monotonic, wall = clock_pair()
    after = time.monotonic()
    assert before <= monotonic <= after
    # the clocks' offset, read again the same way: equal to well within a tick
    again_monotonic, again_wall = clock_pair()
    assert (wall - monotonic) == pytest.approx(again_wall - again_monotonic, abs=1e-3)
    frame = can.Message(
        timestamp=wall - 0.25, arbitration_id=0x181, is_extended_id=False, data=bytes(8)
    )
    assert host_time(frame, monotonic, wall) == pytest.approx(monotonic - 0.25, abs=1e-9)
    frame.timestamp = wall - 10.0  # implausible (older than 5 s): the time of draining
    assert host_time(frame, monotonic, wall) == monotonic


@pytest.mark.parametrize("bound", [0.05, 0.1, 0.3, 1.7, 2.0])
def test_a_command_at_the_bound_is_within_it_as_the_wire_carries_it(bound: float) -> None:
    """float32 rounds 0.05 up to 0.0500000007: the command the loop sends at safety.max_command is
    the float32 next to it toward zero where that happens, so no drive reads more than the bound
    (until 2026-12-25 an ODrive at max_command 0.05 Nm was sent 0.0500000007); CiA 402's whole per
    mille of the rated torque the same way."""
    from drivers.cia402 import Cia402Drive
    from drivers.cia402_options import Cia402Options

    bus = {"interface": "virtual", "channel": unique_channel("wire")}
    odrive = ODriveDrive(bus, node_id=3, input_limit=2.0)
    for sign in (1.0, -1.0):
        sent = odrive.wire_within(sign * bound, bound)
        wire = odrive.wire_value(sent)
        assert abs(wire) <= bound and wire == sent and math.copysign(1.0, wire) == sign
        above = float(np.nextafter(np.float32(abs(wire)), np.float32(np.inf)))
        assert above > bound  # the largest float32 within the bound, not one step less
    # within the bound: the wire's own value of it, no step
    assert odrive.wire_within(0.02, 0.05) == odrive.wire_value(0.02)
    cia402 = Cia402Drive(
        bus, node_id=5, input_limit=0.5, options=Cia402Options(rated_torque_nm=0.2)
    )
    for sign in (1.0, -1.0):  # 167.5 per mille rounds (half to even) to 168: 0.0336 Nm
        sent = cia402.wire_within(sign * 0.0335, 0.0335)
        assert cia402.wire_value(sent) == pytest.approx(sign * 0.0334)
        assert abs(cia402.wire_value(sent)) <= 0.0335
