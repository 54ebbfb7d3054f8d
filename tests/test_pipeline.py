"""The pipeline pairs each sample with the input the drive held over its interval."""

from __future__ import annotations

import pytest

from pieso_hil.config import RunConfig, load_config
from pieso_hil.runtime.wiring import build_pipeline
from tests.conftest import CONFIGS

PERIOD = 0.01  # s


def _pipeline(input_delay_ticks: int):
    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    return build_pipeline(
        config.model_copy(
            update={
                "observer": config.observer.model_copy(
                    update={"input_delay_ticks": input_delay_ticks}
                )
            }
        )
    )


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_each_sample_is_observed_with_the_command_sent_delay_ticks_before_the_newest(
    delay: int,
) -> None:
    pipeline = _pipeline(delay)
    pipeline.sent(0.0)  # what activation left
    assert pipeline.take_sample(0.0, 0.0, 0.0, 0, PERIOD) == "started"
    commands = [0.1 * (k + 1) for k in range(8)]
    for k, u in enumerate(commands, start=1):
        pipeline.sent(u)
        expected = commands[k - 1 - delay] if k - 1 - delay >= 0 else 0.0
        assert pipeline.held == pytest.approx(expected) and pipeline.command == u
        assert pipeline.take_sample(k * PERIOD, 0.0, 0.0, k, PERIOD) == "observed"
        assert pipeline.identification._window.read()[-1, 1] == pytest.approx(
            expected
        )  # u_held, as validation replays it


def test_a_negative_input_delay_is_refused_by_the_config_with_its_range() -> None:
    from pydantic import ValidationError

    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    document = config.model_dump(mode="json")
    document["observer"]["input_delay_ticks"] = -1
    with pytest.raises(ValidationError, match="input_delay_ticks"):
        RunConfig.model_validate(document)


@pytest.mark.parametrize("direction", [1, -1])
def test_the_position_guard_turns_the_motion_back_whichever_way_the_encoder_counts(
    direction: int,
) -> None:
    """A reversed encoder (or motor phase order) makes b < 0 as the host sees it. The guard turns
    the motion back with the identified input's sign: before, it assumed b > 0 and drove such a
    motor out of the excitation window [-50, 50] rad to the safety window (80 rad, a fault)."""
    from pieso_hil.offline.emulated import identify_offline
    from sim.config import load_emulator_config
    from sim.nonideal import NonIdealConfig

    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    emulator = load_emulator_config(config.emulator.config)
    result = identify_offline(
        config, emulator.plant, 90.0, seed=1, nonideal=NonIdealConfig(encoder_direction=direction)
    )
    assert result.diverged_at is None and result.position is not None
    assert result.theta_true[0] * direction > 0  # b as the host sees it
    assert result.pipeline.excitation.guard_activations > 0  # the guard had to act
    low, high = config.excitation.position_window
    assert low - 2.0 < result.position.min() and result.position.max() < high + 2.0
