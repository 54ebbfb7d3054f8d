"""PME1R physics (simulated time), the emulator's drive behaviour, watchdog, faults and its CLI."""

from __future__ import annotations

import math
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from scipy.linalg import expm

from drivers.pme1r import PME1RCodec, PME1RFault, PME1RRequest
from sim.config import EmulatorConfig, load_emulator_config
from sim.emulator import ControlCodec
from sim.pme1r import PAPER_RIGID, PME1RParams, PME1RPhysics, state_matrices
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel, wait_until

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01


def _rigid_velocity(b: float, d: float, q: float, u: float, t: np.ndarray) -> np.ndarray:
    return (b * u + q) / -d * (1.0 - np.exp(d * t))


def _step_response(params: PME1RParams, u: float, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    physics = PME1RPhysics(params)
    velocities = []
    for _ in range(round(seconds / DT)):
        physics.advance(u, DT)
        velocities.append(physics.state.motor_velocity)
    return np.arange(1, len(velocities) + 1) * DT, np.array(velocities)


def test_default_rigid_approximation_is_the_papers_plant() -> None:
    assert PME1RParams().rigid_parameters() == pytest.approx(PAPER_RIGID, rel=1e-12)
    assert load_emulator_config(
        ROOT / "configs/emulator/pme1r.yaml"
    ).plant.rigid_parameters() == pytest.approx(PAPER_RIGID, rel=1e-12)
    assert PME1RParams().with_rigid(30.0, -2.0, 0.3).rigid_parameters() == pytest.approx(
        (30.0, -2.0, 0.3), rel=1e-12
    )
    assert 3.5 < PME1RParams().resonance_hz < 4.5


def test_stiff_link_step_response_matches_the_rigid_model() -> None:
    params = PME1RParams(link_stiffness=5000.0, link_damping=2.0)
    t, v = _step_response(params, 4.0, 3.0)
    rigid = _rigid_velocity(*params.rigid_parameters(), 4.0, t)
    assert np.sqrt(np.mean((v - rigid) ** 2)) < 0.003 * rigid[-1]


def test_compliant_link_shows_its_resonance() -> None:
    params = PME1RParams()
    t, v = _step_response(params, 4.0, 4.0)
    residual = v - _rigid_velocity(*params.rigid_parameters(), 4.0, t)
    spectrum = np.abs(np.fft.rfft(residual - residual.mean()))
    frequencies = np.fft.rfftfreq(len(residual), DT)
    peak = frequencies[1 + np.argmax(spectrum[1:])]
    assert peak == pytest.approx(params.resonance_hz, rel=0.15)
    stiff_t, stiff_v = _step_response(
        PME1RParams(link_stiffness=5000.0, link_damping=2.0), 4.0, 4.0
    )
    assert np.ptp(residual[10:]) > 10 * np.ptp(
        (stiff_v - _rigid_velocity(*params.rigid_parameters(), 4.0, stiff_t))[10:]
    )


def test_amplifier_clamps_the_voltage() -> None:
    clamped, nominal = PME1RPhysics(), PME1RPhysics()
    clamped.advance(50.0, 0.5)
    nominal.advance(10.0, 0.5)
    assert clamped.state == nominal.state


def test_encoder_quantisation_and_velocity_noise_have_the_configured_size() -> None:
    params = PME1RParams(velocity_noise=0.8)
    physics = PME1RPhysics(params, seed=7)
    resolution = params.encoder_resolution
    assert resolution == pytest.approx(2 * math.pi / 16384)
    position_errors, velocity_errors = [], []
    for _ in range(3000):
        physics.advance(1.5, DT)
        position, velocity = physics.measure()
        assert position / resolution == pytest.approx(round(position / resolution), abs=1e-6)
        position_errors.append(position - physics.state.motor_position)
        velocity_errors.append(velocity - physics.state.motor_velocity)
    assert max(abs(e) for e in position_errors) <= resolution / 2 + 1e-12
    assert np.std(position_errors) == pytest.approx(
        resolution / math.sqrt(12), rel=0.1
    )  # uniform quantisation
    assert np.std(velocity_errors) == pytest.approx(0.8, rel=0.1)
    again = PME1RPhysics(params, seed=7)
    again.advance(1.5, DT)
    first = PME1RPhysics(params, seed=7)
    first.advance(1.5, DT)
    assert again.measure() == first.measure()


def test_config_errors_name_the_field_and_range() -> None:
    from pydantic import ValidationError

    from pieso_hil.errors import format_validation_error

    with pytest.raises(ValidationError) as info:
        EmulatorConfig.model_validate({"timing": {"watchdog_timeout": 0}, "plant": {"bogus": 1}})
    line = format_validation_error(info.value, EmulatorConfig, "x.yaml")
    assert (
        "timing.watchdog_timeout" in line and "0.005" in line and "plant.bogus: unknown key" in line
    )


def test_pieso_sim_with_a_bad_config_prints_one_line_and_fails(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant:\n  gear_ratio: 0.5\n")
    result = subprocess.run(
        [sys.executable, "-m", "sim", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert (
        result.stderr.count("\n") == 1
        and "plant.gear_ratio" in result.stderr
        and "Traceback" not in result.stderr
    )


# --- the emulator without real time (deterministic) ------------------------------------------------


def _send(bus: can.BusABC, frames: list[can.Message]) -> None:
    for frame in frames:
        bus.send(frame)


def test_watchdog_zeroes_the_input_exactly_at_its_timeout_in_simulated_time() -> None:
    channel = unique_channel()
    codec = PME1RCodec(1)
    with emulator_on(channel, realtime=False) as emulator, sniffer(channel) as host:
        _send(host, [codec.request(PME1RRequest.ENABLE), codec.command(4.0, 0)])
        emulator.advance_to(0.5)  # no further commands
        stats = emulator.stats
        assert stats.watchdog_trips == 1 and stats.faults == PME1RFault.WATCHDOG_EXPIRED
        assert stats.watchdog_tripped_at - stats.last_command_at == pytest.approx(0.1, abs=1e-9)
        assert stats.applied_input == 0.0 and not stats.enabled
        heartbeats = [
            codec.decode(f)[1]
            for f in drain(host)
            if f.arbitration_id == codec.frame_id("PME1R_Heartbeat")
        ]
        assert (
            heartbeats[-1]["Faults"] == PME1RFault.WATCHDOG_EXPIRED
            and heartbeats[-1]["AppliedVoltage"] == 0.0
        )


def test_invalid_commands_are_counted_flagged_and_never_reach_the_motor() -> None:
    channel = unique_channel()
    codec = PME1RCodec(1)
    raw = lambda voltage: can.Message(
        arbitration_id=0x201, is_extended_id=False, data=struct.pack("<fB", voltage, 1)
    )  # noqa: E731
    with emulator_on(channel, realtime=False) as emulator, sniffer(channel) as host:
        _send(host, [codec.request(PME1RRequest.ENABLE), raw(math.nan)])
        emulator.advance_to(0.05)
        assert (
            emulator.stats.faults & PME1RFault.COMMAND_INVALID
            and emulator.stats.applied_input == 0.0
        )
        _send(host, [raw(math.inf), raw(-12.0), raw(3.0)])  # 3 V ignored: the drive is faulted
        emulator.advance_to(0.2)
        stats = emulator.stats
        assert (stats.commands_received, stats.commands_flagged, stats.commands_ignored) == (
            4,
            3,
            1,
        )
        assert emulator.physics.state.motor_torque == pytest.approx(0.0)
        _send(
            host,
            [
                codec.request(PME1RRequest.CLEAR_FAULTS),
                codec.request(PME1RRequest.ENABLE),
                raw(3.0),
            ],
        )
        emulator.advance_to(0.25)
        assert emulator.stats.enabled and emulator.stats.applied_input == 3.0


def test_fault_knobs_drop_duplicate_and_corrupt_frames_reproducibly() -> None:
    counts = []
    for _ in range(2):
        channel = unique_channel()
        faults = {
            "loss_probability": 0.2,
            "loss_burst": 3,
            "duplicate_probability": 0.1,
            "corrupt_probability": 0.05,
            "seed": 4,
        }
        with (
            emulator_on(channel, realtime=False, faults=faults) as emulator,
            sniffer(channel) as host,
        ):
            emulator.advance_to(5.0)
            frames = drain(host)
            counts.append((len(frames), emulator.stats.fault_counts))
    assert counts[0] == counts[1]
    fault_counts = counts[0][1]
    assert (
        fault_counts.dropped > 0
        and fault_counts.dropped % 1 == 0
        and fault_counts.duplicated > 0
        and fault_counts.corrupted > 0
    )


def test_control_frame_changes_knobs_at_run_time() -> None:
    channel = unique_channel()
    control = ControlCodec()
    with emulator_on(channel, realtime=False) as emulator, sniffer(channel) as host:
        host.send(control.control("silence", 0.5, target=1))
        host.send(control.control("loss_probability", 1.0, target=2))  # another node: ignored
        emulator.advance_to(0.45)
        assert not [f for f in drain(host) if not f.is_extended_id]
        emulator.advance_to(1.0)
        assert len([f for f in drain(host) if f.arbitration_id == 0x181]) == pytest.approx(
            50, abs=2
        )
        host.send(control.control("drive_fault", 1.0, target=1))
        emulator.advance_to(1.2)
        assert emulator.stats.faults & PME1RFault.AMPLIFIER_FAULT
        host.send(control.control("exit", 5.0, target=1))
        emulator.advance_to(1.5)
        assert emulator.stats.crashed


# --- the emulator in real time -----------------------------------------------------------------------


def test_real_time_emulator_sends_100_hz_feedback_and_10_hz_heartbeats() -> None:
    """Counted in the emulator's own stream (heartbeats between 100 consecutive samples), not in a
    window of this machine's time: a loaded host delays frames, it must not change the count."""
    channel = unique_channel()
    codec = PME1RCodec(1)
    feedback_id, heartbeat_id = (
        codec.frame_id("PME1R_Feedback"),
        codec.frame_id("PME1R_Heartbeat"),
    )
    with sniffer(channel) as host, emulator_on(channel) as emulator:
        stream: list[can.Message] = []

        def enough_samples_after_a_heartbeat() -> bool:
            stream.extend(drain(host))
            ids = [f.arbitration_id for f in stream]
            return heartbeat_id in ids and ids[ids.index(heartbeat_id) :].count(feedback_id) >= 106

        wait_until(enough_samples_after_a_heartbeat, 60.0, what="106 samples after a heartbeat")
        ids = [f.arbitration_id for f in stream]
        window = stream[ids.index(heartbeat_id) :]
        samples = [f for f in window if f.arbitration_id == feedback_id][5:106]
        # heartbeats fall on every tenth sample instant: between the 5th and the 105th sample after
        # one (100 sample periods, no instant shared with a heartbeat) lie exactly 10
        first, last = window.index(samples[0]), window.index(samples[-1])
        heartbeats = sum(1 for f in window[first:last] if f.arbitration_id == heartbeat_id)
        counters = [codec.decode(f)[1]["Counter"] for f in samples]
        assert heartbeats == 10
        assert all((b - a) % 256 == 1 for a, b in zip(counters, counters[1:])), counters
        times = [f.timestamp for f in samples]
        assert statistics.median(np.diff(times)) == pytest.approx(0.01, abs=0.003)
        assert emulator.stats.samples >= len(samples)


def test_a_stopped_emulator_first_handles_the_frames_already_queued() -> None:
    """The host's last zero and disable are on the bus when it stops the emulator: they are counted
    (the stop is set before the thread starts here, so the thread's one pass is that final drain)."""
    channel = unique_channel()
    codec = PME1RCodec(1)
    with sniffer(channel) as host, emulator_on(channel, realtime=False) as emulator:
        _send(
            host,
            [
                codec.request(PME1RRequest.ENABLE),
                codec.command(1.5, 0),
                codec.command(0.0, 1),
                codec.request(PME1RRequest.DISABLE),
            ],
        )
        emulator.stop()
        emulator.start()
        emulator.join(2.0)
        assert not emulator.running
        stats = emulator.stats
        assert (stats.commands_received, stats.last_command, stats.enabled) == (2, 0.0, False)


def test_real_time_watchdog_zeroes_the_input_when_commands_stop() -> None:
    channel = unique_channel()
    codec = PME1RCodec(1)
    with sniffer(channel) as host, emulator_on(channel, tolerant=False) as emulator:
        host.send(codec.request(PME1RRequest.ENABLE))
        for sequence in range(20):  # 200 ms of commands at 100 Hz, then silence
            host.send(codec.command(5.0, sequence))
            wait_until(
                lambda: emulator.stats.commands_received > sequence, 30.0, what="the command"
            )
            time.sleep(0.01)  # the host's tick period, not synchronisation
        stopped_at = emulator.stats.last_command_at
        wait_until(
            lambda: emulator.stats.watchdog_trips, 30.0, what="the watchdog"
        )  # the emulator's thread
        # times the trip on its own clock (below); waiting for the thread to get to it is not the subject
        stats = emulator.stats
        assert stats.applied_input == 0.0 and stats.faults == PME1RFault.WATCHDOG_EXPIRED
        reaction = stats.watchdog_tripped_at - stopped_at
        assert (
            0.1 - 1e-6 <= reaction < 0.1 + 0.1
        )  # documented timeout 0.1 s, plus this machine's wake-up latency
        drain(host)  # heartbeats from before the trip
        heartbeat = wait_until(
            lambda: next(
                (
                    codec.decode(f)[1]
                    for f in drain(host)
                    if f.arbitration_id == codec.frame_id("PME1R_Heartbeat")
                ),
                None,
            ),
            30.0,
            what="a heartbeat after the trip",
        )
        assert (
            heartbeat["AppliedVoltage"] == 0.0
            and heartbeat["Faults"] == PME1RFault.WATCHDOG_EXPIRED
        )


def test_the_linear_joint_is_solved_exactly_over_intervals_of_any_length() -> None:
    """Without Coulomb friction each interval is the matrix exponential of the joint's equations:
    1 V steps over 300 intervals of 1 us to 50 ms (a frame's arrival ends one anywhere) give the
    state of scipy's expm of the zero-order-hold system to 1e-9 of its range (rounding, grown over
    300 steps), for the shipped, a stiff and an undamped link."""
    rng = np.random.default_rng(7)
    intervals = np.concatenate([[1e-6, 0.01, 0.01], rng.uniform(1e-4, 0.05, 297)])
    for link in ({}, {"link_stiffness": 1e4}, {"link_damping": 0.0}):
        params = PME1RParams(velocity_noise=0.0, **link)
        physics = PME1RPhysics(params)
        a, b = state_matrices(params)
        augmented = np.zeros((5, 5))
        augmented[:4, :4], augmented[:4, 4] = a, b
        x = np.zeros(4)
        states, reference = [], []
        for k, dt in enumerate(intervals):
            u = 1.0 if (k // 25) % 2 == 0 else -1.0
            physics.advance(u, float(dt))
            step = expm(augmented * dt)
            x = step[:4, :4] @ x + step[:4, 4] * physics.motor_torque_from_voltage(u)
            state = physics.state
            states.append((state.motor_position, state.motor_velocity, state.load_position))
            reference.append((x[0], x[1], x[2]))
        states_a, reference_a = np.array(states), np.array(reference)
        assert np.ptp(reference_a[:, 1]) > 5.0  # rad/s: the steps moved the motor
        assert physics.time == pytest.approx(intervals.sum(), rel=1e-12)
        scale = np.ptp(reference_a, axis=0)
        assert np.all(np.abs(states_a - reference_a) <= 1e-9 * scale + 1e-15), link
