"""The safety monitor's rules on their own: the feedback watchdog, the hard bound, send failures."""

from __future__ import annotations

import math

import pytest

from pieso_hil.runtime.safety import SafetyMonitor, SafetySettings

PERIOD = 0.01  # s


def _monitor(timeout_ticks: int = 3) -> SafetyMonitor:
    return SafetyMonitor(
        SafetySettings(max_command=2.0, feedback_timeout_ticks=timeout_ticks, loop_period_s=PERIOD)
    )


@pytest.mark.parametrize("timeout_ticks", [1, 3, 20])
@pytest.mark.parametrize("phase", [0.0, 0.5, 0.99])
def test_n_ticks_a_period_apart_without_a_sample_trip_at_exactly_n(
    timeout_ticks: int, phase: float
) -> None:
    """Whatever the phase of the sample's arrival within its tick's period, the Nth tick without a
    new sample trips and the (N - 1)th does not."""
    monitor = _monitor(timeout_ticks)
    received = -phase * PERIOD  # in the period before the tick at t = 0 that took it
    for looks in range(1, timeout_ticks):
        assert monitor.check_feedback(0.0, looks * PERIOD, received, looks) is None
    fault = monitor.check_feedback(0.0, timeout_ticks * PERIOD, received, timeout_ticks)
    assert (
        fault is not None
        and fault.code == "stale_feedback"
        and fault.ticks_since_new_sample == timeout_ticks
    )


def test_ticks_run_back_to_back_after_a_stall_are_not_n_periods_without_feedback() -> None:
    """Catch-up ticks look at the bus within a moment: that a sample 13 ms old is the newest is no
    evidence that the drive went quiet (the CI failure this rule fixes: 20 looks, 13 ms)."""
    monitor = _monitor(20)
    assert monitor.check_feedback(0.0, 0.013, 0.0, 20) is None
    assert monitor.check_feedback(0.0, 0.013, 0.0, 25) is None
    assert monitor.fault is None
    fault = monitor.check_feedback(
        0.0, 0.19, 0.0, 25
    )  # the same looks, 19 periods after the sample
    assert fault is not None and fault.code == "stale_feedback"


def test_no_sample_yet_never_trips_and_a_fault_latches() -> None:
    monitor = _monitor(1)
    assert monitor.check_feedback(0.0, 10.0, None, 1000) is None
    first = monitor.check_feedback(1.0, 1.0, 0.0, 5)
    assert first is not None
    later = monitor.report(2.0, "drive_fault", "later")
    assert later is first and [f.code for f in monitor.history] == ["stale_feedback", "drive_fault"]


def test_the_bound_clamps_and_non_finite_commands_become_zero() -> None:
    monitor = _monitor()
    assert monitor.clamp(1.5) == 1.5 and monitor.clamp(-7.0) == -2.0 and monitor.clamp(2.5) == 2.0
    assert monitor.clamp(math.nan) == 0.0 and monitor.clamp(-math.inf) == 0.0
    assert monitor.clamped == 2 and monitor.non_finite_commands == 2


def test_send_failures_stop_only_when_in_a_row() -> None:
    monitor = _monitor()
    for _ in range(4):
        assert monitor.sent(False, 0.0, "x") is None
        assert monitor.sent(False, 0.0, "x") is None
        assert monitor.sent(True, 0.0) is None
    fault = [monitor.sent(False, 0.0, "bus down") for _ in range(3)][-1]
    assert fault is not None and fault.code == "send_failed" and "3 sends in a row" in fault.message
    assert monitor.send_failures_total == 11
