"""The convergence verdict over its settling window (pieso_hil.core.identification)."""

from __future__ import annotations

import numpy as np

from pieso_hil.core.identification import ConvergenceMonitor, ConvergenceSettings


def _reference(
    recorded: list[tuple[float, np.ndarray]], t: float, rate: float, s: ConvergenceSettings
) -> tuple[str, np.ndarray | None, np.ndarray | None]:
    """The verdict from the window's estimates as a plain list, oldest first."""
    if not recorded or t - recorded[0][0] < s.settle_window_s - 1e-9:
        return "warming up", None, None
    values = np.array([theta for _, theta in recorded])
    mean = values.mean(axis=0)
    spread = (values.max(axis=0) - values.min(axis=0)) / np.maximum(np.abs(mean), s.floor)
    if rate * s.settle_window_s < s.min_time_constants:
        return "insufficient excitation", mean, spread
    return ("converged" if bool(np.all(spread <= s.tolerance)) else "settling"), mean, spread


def test_the_verdict_reads_exactly_the_last_window_of_estimates_as_the_ring_wraps() -> None:
    settings = ConvergenceSettings(settle_window_s=1.0, tolerance=0.01)
    monitor = ConvergenceMonitor(settings, adapting=True, record_every_s=0.125)
    capacity = int(settings.settle_window_s / 0.125) + 1
    rng = np.random.default_rng(7)
    recorded: list[tuple[float, np.ndarray]] = []
    verdicts = []
    for i in range(60):  # the ring of 9 wraps six times
        t = 0.125 * i  # exact in binary: every estimate is recorded
        # settling, then steady within the band, then a step of 5 % that must leave the window
        theta = np.array([25.0, -1.5, -0.5]) * (1.0 + (0.05 if 30 <= i < 33 else 0.0))
        theta = theta * (1.0 + (0.2 / (1 + i) if i < 12 else 0.0) + 1e-4 * rng.standard_normal(3))
        rate = 0.5 if 40 <= i < 45 else 10.0  # a stretch without excitation
        verdict = monitor.update(t, theta, rate)
        recorded = (recorded + [(t, theta.copy())])[-capacity:]
        expected, mean, spread = _reference(recorded, t, rate, settings)
        assert verdict == expected, i
        if mean is not None:
            assert monitor.window_mean is not None and monitor.spread is not None
            assert np.array_equal(monitor.window_mean, mean), i
            assert np.array_equal(monitor.spread, spread), i
        verdicts.append(verdict)
    assert verdicts[0] == "warming up"
    assert {"settling", "converged", "insufficient excitation"} <= set(verdicts)
    # converged before the step, settling while it is in the window, converged once it left
    assert (
        verdicts[29] == "converged" and verdicts[35] == "settling" and verdicts[55] == "converged"
    )
