"""The emulator as a real drive (sim/nonideal.py): each knob does what it names, the default is exact."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from drivers.pme1r import PME1RCodec, PME1RRequest
from pieso_hil.errors import format_validation_error
from sim.config import EmulatorConfig, load_emulator_config
from sim.nonideal import NonIdealConfig, NonIdealPhysics, TransportDelay, make_physics
from sim.pme1r import PME1RParams, PME1RPhysics
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01
STIFF = PME1RParams(velocity_noise=0.0)


def _velocities(physics: PME1RPhysics, u: float, seconds: float) -> np.ndarray:
    out = []
    for _ in range(round(seconds / DT)):
        physics.advance(u, DT)
        out.append(physics.state.motor_velocity)
    return np.array(out)


def test_defaults_are_the_exact_plant() -> None:
    assert (
        NonIdealConfig().exact
        and type(make_physics(PME1RParams(), NonIdealConfig())) is PME1RPhysics
    )
    assert (
        type(make_physics(PME1RParams(), NonIdealConfig(delay_ticks=2))) is PME1RPhysics
    )  # a delay is not physics
    assert EmulatorConfig().nonideal.exact


def test_coulomb_friction_lowers_the_steady_velocity_by_its_level() -> None:
    friction = 1.5e-3  # Nm = 1.5 rad/s^2 with J = 1e-3
    plain = _velocities(PME1RPhysics(STIFF), 0.5, 5.0)
    rough = _velocities(NonIdealPhysics(STIFF, NonIdealConfig(coulomb_nm=friction)), 0.5, 5.0)
    b, d, q = STIFF.rigid_parameters()
    assert plain[-1] == pytest.approx((b * 0.5 + q) / -d, rel=1e-3)
    assert rough[-1] == pytest.approx((b * 0.5 + q - friction / STIFF.total_inertia) / -d, rel=1e-3)


def test_asymmetric_friction_and_stribeck_breakaway() -> None:
    nonideal = NonIdealConfig(
        coulomb_nm=1e-3, coulomb_negative_nm=2e-3, breakaway_nm=3e-3, stribeck_velocity=0.5
    )
    physics = NonIdealPhysics(STIFF, nonideal)
    assert physics.friction_torque(10.0) == pytest.approx(1e-3, rel=1e-6)
    assert physics.friction_torque(-10.0) == pytest.approx(-2e-3, rel=1e-6)
    assert physics.friction_torque(0.1) == pytest.approx(
        3e-3 - 2e-3 * (1 - math.exp(-0.04)), rel=1e-3
    )
    assert nonideal.friction_level(1e-3) == pytest.approx((1.0, 2.0))
    # a voltage below the breakaway holds the motor at rest; above it, it moves
    threshold = 3e-3 / STIFF.torque_per_volt - STIFF.amplifier_offset  # V
    assert abs(_velocities(NonIdealPhysics(STIFF, nonideal), 0.8 * threshold, 2.0)[-1]) < 0.05
    assert _velocities(NonIdealPhysics(STIFF, nonideal), 1.5 * threshold, 2.0)[-1] > 1.0


def test_cogging_ripples_at_its_period_count() -> None:
    nonideal = NonIdealConfig(cogging_nm=2e-3, cogging_periods=12)
    physics = NonIdealPhysics(STIFF, nonideal)
    velocity = _velocities(physics, 1.0, 6.0)[-300:]  # steady ~16 rad/s
    ripple = velocity - _velocities(PME1RPhysics(STIFF), 1.0, 6.0)[-300:]
    # about A / J / (2 pi f) = 2 rad/s^2 / (2 pi 30 Hz) in amplitude
    assert 0.003 < np.std(ripple) < 0.05
    spectrum = np.abs(np.fft.rfft(ripple - ripple.mean()))
    peak_hz = np.fft.rfftfreq(len(ripple), DT)[int(np.argmax(spectrum))]
    expected = 12 * np.mean(velocity) / (2 * math.pi)  # Hz, aliased by the 100 Hz sampling
    aliased = abs((expected + 50.0) % 100.0 - 50.0)
    assert peak_hz == pytest.approx(aliased, abs=0.5)


def test_backlash_decouples_the_load_inside_the_gap() -> None:
    params = PME1RParams(velocity_noise=0.0)
    gap = NonIdealPhysics(params, NonIdealConfig(backlash_rad=0.05))
    gap.advance(0.3, 0.05)  # the motor crosses part of its gap: the load stays put
    assert gap.state.load_velocity == 0.0 and gap.state.motor_velocity > 0
    tight = PME1RPhysics(params)
    tight.advance(0.3, 0.05)
    assert tight.state.load_velocity != 0.0


def test_saturation_clips_voltage_and_torque() -> None:
    volts = NonIdealPhysics(STIFF, NonIdealConfig(voltage_saturation=2.0))
    assert volts.motor_torque_from_voltage(5.0) == pytest.approx(
        STIFF.torque_per_volt * (2.0 + STIFF.amplifier_offset)
    )
    torque = NonIdealPhysics(STIFF, NonIdealConfig(torque_saturation=0.01))
    assert torque.motor_torque_from_voltage(5.0) == pytest.approx(0.01)
    torque.advance_torque(0.2, DT)
    assert torque.state.motor_torque == pytest.approx(0.01)


def test_a_reversed_encoder_reports_the_same_motion_negated() -> None:
    noisy = PME1RParams()  # the noise too: the same seed draws the same sequence
    plain = PME1RPhysics(noisy, seed=3)
    reversed_ = make_physics(noisy, NonIdealConfig(encoder_direction=-1), seed=3)
    assert isinstance(reversed_, NonIdealPhysics)
    for k in range(200):
        u = 0.5 if (k // 50) % 2 == 0 else -0.3
        plain.advance(u, DT)
        reversed_.advance(u, DT)
        position, velocity = plain.measure()
        assert reversed_.measure() == (-position, -velocity)
    b, d, q = plain.rigid_parameters()
    assert reversed_.rigid_parameters() == (-b, d, -q)
    assert reversed_._modes is not None  # still solved exactly, not by RK4


def test_transport_delay_holds_samples_back_by_whole_ticks() -> None:
    delay = TransportDelay(2)
    assert [delay.push((float(i), 0.0))[0] for i in range(5)] == [0.0, 0.0, 0.0, 1.0, 2.0]
    assert [TransportDelay(0).push((float(i), 0.0))[0] for i in range(3)] == [0.0, 1.0, 2.0]


def test_emulator_feedback_arrives_delay_ticks_late() -> None:
    codec = PME1RCodec(1)

    def positions(delay_ticks: int) -> list[float]:
        channel = unique_channel()
        plant = {"velocity_noise": 0.0}
        with (
            emulator_on(
                channel, realtime=False, plant=plant, nonideal={"delay_ticks": delay_ticks}
            ) as emulator,
            sniffer(channel) as host,
        ):
            host.send(codec.request(PME1RRequest.ENABLE))
            host.send(codec.command(2.0, 0))
            for k in range(1, 30):
                emulator.advance_to(k * 0.01)
                host.send(codec.command(2.0, k % 256))
            feedback = codec.frame_id("PME1R_Feedback")
            return [
                codec.decode(f)[1]["Position"] for f in drain(host) if f.arbitration_id == feedback
            ]

    direct, late = positions(0), positions(2)
    assert len(direct) == len(late) >= 25
    assert late[2:20] == pytest.approx(direct[:18], abs=1e-9) and direct[5] > 0


def test_nonideal_config_errors_name_the_field_and_range(tmp_path: Path) -> None:
    with pytest.raises(ValidationError) as info:
        EmulatorConfig.model_validate({"nonideal": {"delay_ticks": 50, "coggin_nm": 1}})
    line = format_validation_error(info.value, EmulatorConfig, "x.yaml")
    assert (
        "nonideal.delay_ticks" in line
        and "20" in line
        and "nonideal.coggin_nm: unknown key" in line
    )
    with pytest.raises(ValidationError, match="breakaway_nm"):
        NonIdealConfig(coulomb_nm=2e-3, breakaway_nm=1e-3)


def test_shipped_realistic_emulator_has_friction_delay_and_cogging() -> None:
    config = load_emulator_config(ROOT / "configs" / "emulator" / "pme1r_realistic.yaml")
    n = config.nonideal
    assert n.coulomb_nm > 0 and 1 <= n.delay_ticks <= 2 and n.cogging_nm > 0
    assert config.plant.rigid_parameters() == pytest.approx((25.3, -1.54, -0.50))


def test_shipped_realistic_run_config_models_friction_and_the_delay() -> None:
    from pieso_hil.config import RunConfig, load_config

    config = load_config(ROOT / "configs" / "pme1r_realistic.yaml", RunConfig)
    emulator = load_emulator_config(ROOT / config.emulator.config)
    assert config.observer.friction is not None and config.observer.friction.kind == "coulomb"
    assert config.observer.input_delay_ticks == emulator.nonideal.delay_ticks
