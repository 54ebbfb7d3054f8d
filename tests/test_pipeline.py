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


LATE = 0.25  # of the period: a command reached the drive that long after the sample it answers


def _take(pipeline, counter: int):
    """One sample through the pipeline as the loop takes it; the observer step it was given."""
    step = pipeline.begin_sample(counter * PERIOD, 0.0, 0.0, counter, PERIOD)
    pipeline.identification.observer.step(step.position, step.u_held, step.dt)
    assert pipeline.end_sample(step) == "observed"
    return step


def _started(delay: int = 0):
    pipeline = _pipeline(delay)
    pipeline.sent(0.0)  # what activation left
    assert pipeline.take_sample(0.0, 0.0, 0.0, 0, PERIOD) == "started"
    return pipeline


def test_a_command_sent_again_before_a_new_sample_keeps_its_latency_and_its_step() -> None:
    """A tick without a new sample sends its command again: the drive has held it since its first
    sending, so the interval still holds the command before for the first's latency, and the
    latency term still has its step (before 2026-12-25 the resend took the command's place: the
    interval was given 0.5 held throughout and no step)."""
    pipeline = _started()
    pipeline.sent(0.5, LATE * PERIOD)  # answers sample 0
    pipeline.sent(0.5)  # the next tick brought no sample: sent again, answering none
    step = _take(pipeline, 1)
    assert step.u_held == pytest.approx(0.5 + LATE * (0.0 - 0.5)) and step.input_step == -0.5
    assert pipeline.command == 0.5


def test_two_samples_of_one_tick_share_no_command_the_second_holds_it_throughout() -> None:
    """A late tick takes two samples before it sends: the command before them reached the drive
    in the first's interval, the second's held it throughout (before 2026-12-25 the second was
    given the first's latency blend and step again)."""
    pipeline = _started()
    pipeline.sent(0.5, LATE * PERIOD)
    first, second = _take(pipeline, 1), _take(pipeline, 2)
    assert (first.u_held, first.input_step) == (pytest.approx(0.5 - LATE * 0.5), -0.5)
    assert (second.u_held, second.input_step) == (0.5, 0.0)


def test_a_lost_sample_s_interval_holds_the_command_before_for_its_latency_s_share_of_two() -> None:
    """The latency's share is of the interval the sample ends: after a lost sample two periods
    (before 2026-12-25 of one: the command before was taken as held twice as long)."""
    pipeline = _started()
    pipeline.sent(0.5, LATE * PERIOD)
    pipeline.sent(0.5)  # the tick whose sample was lost
    step = pipeline.begin_sample(2 * PERIOD, 0.0, 0.0, 2, PERIOD)  # the counter advanced by 2
    assert step.dt == pytest.approx(2 * PERIOD)
    assert step.u_held == pytest.approx(0.5 + LATE / 2 * (0.0 - 0.5))


def test_an_input_delay_counts_samples_not_commands_sent() -> None:
    """With one sample of input delay an interval held what the sample before it found sent;
    a late tick's two samples found the same (before 2026-12-25 the second was given the
    command before, one command behind)."""
    pipeline = _started(delay=1)
    pipeline.sent(0.1)
    _take(pipeline, 1)
    pipeline.sent(0.2)
    _take(pipeline, 2)  # found 0.2
    late = _take(pipeline, 3)  # the same tick: found 0.2 too
    pipeline.sent(0.3)
    after = _take(pipeline, 4)
    assert (late.u_held, late.input_step) == (0.2, pytest.approx(0.1 - 0.2))
    assert (after.u_held, after.input_step) == (0.2, 0.0)


def test_an_input_delay_counts_the_drive_s_periods_a_lost_sample_s_included() -> None:
    """One period of input delay, a sample lost: the two-period interval holds, period by period,
    what each period's sample found (the lost one's too), and the sample after it holds the
    resent command throughout (a review of 4d84059 found the lost period uncounted: the next
    sample was given the blend and step of the command before)."""
    pipeline = _started(delay=1)
    pipeline.sent(0.1, LATE * PERIOD)
    _take(pipeline, 1)
    pipeline.sent(0.2, LATE * PERIOD)
    pipeline.sent(0.2)  # sample 2 is lost: its tick sends the command again
    gap = _take(pipeline, 3)
    pipeline.sent(0.3, LATE * PERIOD)
    after = _take(pipeline, 4)
    # periods 2 and 3 held what samples 1 and 2 found: 0.1 after 0, then 0.2 after 0.1
    assert gap.u_held == pytest.approx(((0.1 - LATE * 0.1) + (0.2 - LATE * 0.1)) / 2)
    assert gap.input_step == pytest.approx(-0.2)
    assert (after.u_held, after.input_step) == (0.2, 0.0)


def test_the_samples_before_the_first_taken_count_their_periods() -> None:
    """A replay whose window starts mid-log passes the samples before it without taking them:
    each counts its period, so an input delay pairs the first intervals with the commands they
    found, not with zero (a review of 4d84059 found them dropped)."""
    pipeline = _pipeline(2)
    pipeline.pass_sample(8)
    pipeline.sent(0.4)
    pipeline.pass_sample(9)
    pipeline.sent(0.5)
    assert pipeline.take_sample(10 * PERIOD, 0.0, 0.0, 10, PERIOD) == "started"
    pipeline.sent(0.6)
    first = _take(pipeline, 11)
    assert (first.u_held, first.input_step) == (0.4, pytest.approx(-0.4))


@pytest.mark.parametrize("delay", [1, 2])
def test_with_an_input_delay_a_tenth_of_the_samples_lost_identify_as_none_lost(delay: int) -> None:
    """The stiff link (in the model class), its feedback ``delay`` periods late and configured so,
    30 s: with a tenth of the samples lost (each lost tick sends its command again) the window's
    fit is as close as without losses (before 2026-12-25, pairing by commands sent: b 0.11 to
    0.24 % off, q 1.3 %, seed 1; now within 0.01 %, as without)."""
    from pieso_hil.offline.emulated import identify_offline
    from sim.config import load_emulator_config
    from sim.nonideal import NonIdealConfig

    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    config = config.model_copy(
        update={"observer": config.observer.model_copy(update={"input_delay_ticks": delay})}
    )
    plant = load_emulator_config(config.emulator.config).plant.model_copy(
        update={"link_stiffness": 1e4}
    )
    errors = []
    for loss in (0.0, 0.1):
        run = identify_offline(
            config,
            plant,
            30.0,
            seed=1,
            nonideal=NonIdealConfig(delay_ticks=delay),
            sample_loss=loss,
        )
        assert run.intervals is not None
        errors.append((run.intervals.theta_ls - run.theta_true) / abs(run.theta_true) * 100)
    none_lost, lost = errors
    assert lost[:2] == pytest.approx(none_lost[:2], abs=0.02)  # b, d: % of the truth
    assert lost[2] == pytest.approx(none_lost[2], abs=0.1)  # q


def test_a_source_without_a_counter_counts_a_period_a_sample_whatever_its_stamps_jitter() -> None:
    """A CSV's rows are a period each: with one period of input delay each row's interval held
    the command before the row before, though the rows' times jitter by 0.3 of a period (a review
    of f896479 found 1.6 periods counted as 2, and the pairing shifted)."""
    pipeline = _pipeline(1)
    pipeline.sent(0.0)
    pipeline.observe(0.0, 0.0, 0.0, None)
    commands = [0.1 * (k + 1) for k in range(8)]
    t = 0.0
    for k, u in enumerate(commands, start=1):
        pipeline.sent(u)
        dt = PERIOD * (1.6 if k % 2 else 0.4)
        t += dt
        pipeline.observe(t, 0.0, 0.0, dt)
        expected = commands[k - 2] if k >= 2 else 0.0
        assert pipeline.identification._window.read()[-1, 1] == pytest.approx(expected)


def test_a_sample_before_the_window_counts_its_period_a_late_tick_s_resend_does_not() -> None:
    """A replay's window starts at a sample that came a tick late (its tick sent the command
    again): with two periods of delay the second sample taken holds what the sample two periods
    before it found, counted from the samples before the window, not from the commands (a
    review of f896479 found the resend counted as a period)."""
    pipeline = _pipeline(2)
    pipeline.pass_sample(8)  # before the window: not taken
    pipeline.sent(0.1)
    pipeline.pass_sample(9)
    pipeline.sent(0.2)
    pipeline.sent(0.2)  # sample 10 came late: its tick sent the command again
    assert pipeline.take_sample(10 * PERIOD, 0.0, 0.0, 10, PERIOD) == "started"
    second = _take(pipeline, 11)
    assert (second.u_held, second.input_step) == (0.1, pytest.approx(-0.1))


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
