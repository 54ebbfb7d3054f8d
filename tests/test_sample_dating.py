"""Dating samples by the drive's clock: a frame's own delay counts in a command's latency."""

from __future__ import annotations

import numpy as np
import pytest

from pieso_hil.core.sample_dating import SampleDating

PERIOD = 0.01  # s
OFFSET = 1.7e9  # s: the bus stamps' (wall) clock at the drive's time 0


def test_a_sample_is_dated_by_the_least_delay_of_the_window() -> None:
    rng = np.random.default_rng(3)
    dating = SampleDating(window=50)
    delays = 0.0004 + rng.exponential(0.001, 400)  # s: the frame's delay after its sample
    for k, delay in enumerate(delays):
        sample_time = k * PERIOD
        dated = dating.date(sample_time, OFFSET + sample_time + delay)
        least = delays[max(0, k - 49) : k + 1].min()
        assert dated == pytest.approx(OFFSET + sample_time + least, abs=1e-6), k
    # the least delay is what the stamps cannot show: dated samples are never later than taken
    # plus it, and the rest of each frame's delay moves into the latency
    assert dating.date(400 * PERIOD, OFFSET + 400 * PERIOD + 0.003) < OFFSET + 400 * PERIOD + 0.003


def test_the_window_follows_a_drift_and_starts_again_after_a_jump() -> None:
    dating = SampleDating(window=10, reset_s=1.0)
    drift = -50e-6  # s a sample: the host's clock slower than the drive's (an extreme 0.5 %)
    for k in range(600):
        stamp = OFFSET + k * PERIOD + k * drift
        # a falling offset is always the newest: dated at the frame's own stamp
        assert dating.date(k * PERIOD, stamp) == pytest.approx(stamp, abs=1e-6)
    # the drive's counter started again: its time jumps back 6 s, the offset up by 6 s
    restarted = OFFSET + 600 * PERIOD + 0.002
    assert dating.date(0.0, restarted) == pytest.approx(restarted, abs=1e-6)
    assert dating.date(PERIOD, restarted + PERIOD + 0.001) == pytest.approx(
        restarted + PERIOD, abs=1e-6
    )
    with pytest.raises(ValueError, match="window"):
        SampleDating(window=0)


def test_a_command_s_latency_counts_its_sample_frame_s_delay(tmp_path) -> None:
    """The pipeline's latency of a command: from when its sample was taken, so a frame that left
    2 ms later than the others adds 2 ms (before, the latency ran from the frame's stamp)."""
    from pieso_hil.config import RunConfig
    from pieso_hil.config.base import load_config
    from pieso_hil.runtime.wiring import build_pipeline
    from tests.conftest import CONFIGS

    pipeline = build_pipeline(load_config(CONFIGS / "pme1r_demo.yaml", RunConfig))
    for k in range(20):
        sample_time = k * PERIOD
        stamp = OFFSET + sample_time + 0.0003
        assert pipeline.command_latency(stamp + 0.004, sample_time, stamp) == pytest.approx(
            0.004, abs=1e-6
        )
    late = OFFSET + 20 * PERIOD + 0.0023  # this frame left 2 ms after the usual
    assert pipeline.command_latency(late + 0.004, 20 * PERIOD, late) == pytest.approx(
        0.006, abs=1e-6
    )


def test_a_command_s_latency_rests_on_every_sample_used_not_on_the_commands_between() -> None:
    """A live run takes the samples its drives sent while they enabled in its first tick; its log
    has the enabling's zero commands between those samples, and its replay answered each with
    the sample before it. The dating window was fed the answered samples only, so the replay's
    held a sample the live run's did not, and the two runs' estimates parted (1e-6 on b). Every
    sample the pipeline uses is now dated, whatever the commands between."""
    from pieso_hil.config import RunConfig
    from pieso_hil.config.base import load_config
    from pieso_hil.runtime.wiring import build_pipeline
    from tests.conftest import CONFIGS

    config = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig)
    delays = [0.0002, 0.0011, 0.0009, 0.0015]  # s: the first frame left soonest
    samples = [(k * PERIOD, OFFSET + k * PERIOD + delay) for k, delay in enumerate(delays)]
    live, replay = build_pipeline(config), build_pipeline(config)
    for k, (sample_time, stamp) in enumerate(samples):  # live: all four in one tick
        live.take_sample(sample_time, 0.0, 0.0, k, PERIOD, stamp=stamp)
    for k, (sample_time, stamp) in enumerate(samples):  # the log: a zero command after each
        replay.take_sample(sample_time, 0.0, 0.0, k, PERIOD, stamp=stamp)
        if k < 3:
            sent = stamp + 0.0005
            replay.sent(0.0, replay.command_latency(sent, sample_time, stamp))
    sent = samples[-1][1] + 0.004
    expected = sent - (samples[-1][0] + OFFSET + delays[0])  # dated by the least delay
    assert live.command_latency(sent, *samples[-1]) == pytest.approx(expected, abs=1e-9)
    assert replay.command_latency(sent, *samples[-1]) == live.command_latency(sent, *samples[-1])
