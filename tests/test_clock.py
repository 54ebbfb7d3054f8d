"""The loop's deadline clock on a fake time source: missed deadlines, overruns, the run's end."""

from __future__ import annotations

import math

import pytest

from pieso_hil.runtime.clock import DeadlineClock, LoopStats


class FakeTime:
    """A monotonic clock that moves only when slept on or pushed."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def make_clock(fake: FakeTime, max_catch_up: int = 5) -> DeadlineClock:
    return DeadlineClock(0.01, max_catch_up=max_catch_up, now=fake, sleep=fake.sleep)


def test_on_time_ticks_are_run_and_nothing_is_missed() -> None:
    fake = FakeTime()
    clock = make_clock(fake)
    clock.start()
    for _ in range(10):
        assert abs(clock.wait()) < 1e-12
        clock.done(0.0)
    assert (clock.stats.ticks, clock.stats.ticks_run, clock.stats.missed_deadlines) == (10, 10, 0)
    assert clock.stats.overruns == 0


def test_a_long_stall_counts_the_deadlines_slept_through_as_missed() -> None:
    fake = FakeTime()
    clock = make_clock(fake, max_catch_up=5)
    clock.start()
    clock.wait()
    clock.done(0.0)
    fake.now += 0.105  # stalled through ten deadlines
    clock.wait()
    clock.done(0.0)
    stats = clock.stats
    assert stats.missed_deadlines == 9 and stats.ticks == 11 and stats.ticks_run == 2
    assert stats.ticks == stats.ticks_run + stats.missed_deadlines


def test_a_stall_within_the_catch_up_is_run_late_not_skipped() -> None:
    fake = FakeTime()
    clock = make_clock(fake, max_catch_up=5)
    clock.start()
    fake.now += 0.035
    lateness = clock.wait()
    clock.done(lateness)
    assert clock.stats.missed_deadlines == 0 and abs(lateness - 0.035) < 1e-9
    assert clock.stats.overruns == 1


def test_missed_deadlines_never_count_past_the_end_of_the_run() -> None:
    """A late last wake runs the last tick: ticks equals the run's total, never more."""
    fake = FakeTime()
    clock = make_clock(fake, max_catch_up=0)
    clock.start()
    total = 10
    while clock.stats.ticks < total:
        if clock.stats.ticks == 8:
            fake.now += 0.5  # the machine stalls through the run's end
        lateness = clock.wait(total)
        clock.done(lateness)
    stats = clock.stats
    assert stats.ticks == total
    assert stats.ticks_run + stats.missed_deadlines == total
    assert (stats.ticks_run, stats.missed_deadlines) == (9, 1)


def test_the_cpu_total_counts_every_tick_run_beyond_the_kept_figures() -> None:
    stats = LoopStats(period_s=0.01, capacity=2)
    for cpu in (1e-3, math.nan, 2e-3, 4e-3):  # nan: a tick whose CPU time was not measured
        stats.record(0.0, 5e-3, cpu)
        stats.ticks += 1
        stats.ticks_run += 1
    assert stats.cpu_s.size == 2  # the figures of the newest two ticks
    assert stats.summary()["tick_cpu_total_s"] == pytest.approx(7e-3, abs=1e-15)
