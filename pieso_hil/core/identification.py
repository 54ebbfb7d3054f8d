"""Evidence that the identified parameters can be trusted: excitation and convergence.

:class:`ExcitationMonitor` measures persistency of excitation (paper, Assumption 3 and Corollary 1)
as the smallest eigenvalue of an exponentially windowed integral of ``psi^T psi``, weighted the way
the adaptation law sees it: ``rate = lambda_min(avg(Gamma^1/2 psi_n^T psi_n Gamma^1/2))`` with
``psi_n`` the regressor divided by the law's normalisation. It is the slowest rate (1/s) at which
the adaptation currently corrects any direction of ``theta_tilde``: averaged over the window,
and for an observer fast against that rate, ``theta_tilde`` decays about as ``exp(-rate t)`` (an
approximation: the paper's bound carries the excitation's own constants and the observer's lag).

:class:`ConvergenceMonitor` gives the verdict: converged when every estimate has stayed within a
relative band over the settling window AND that window spans enough time constants of the slowest
direction (``rate * window >= min_time_constants``). Settled estimates without that excitation
are not evidence: a parameter that is not excited does not move either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["ConvergenceMonitor", "ConvergenceSettings", "ExcitationMonitor", "Verdict"]

Verdict = Literal[
    "warming up",
    "no adaptation",
    "insufficient excitation",
    "model mismatch",
    "settling",
    "converged",
]


class ExcitationMonitor:
    """Windowed information matrix of the regressor, as the adaptation law weights it."""

    def __init__(
        self,
        gamma: tuple[float, ...],
        window_s: float,
        normalization: tuple[float, float] | None = None,
    ) -> None:
        if not window_s > 0:
            raise ValueError(f"excitation window must be > 0 s, got {window_s}")
        self.window_s = float(window_s)
        self._sqrt_gamma = np.sqrt(np.asarray(gamma, dtype=float))
        self._normalization = (
            normalization  # (max_rate, floor) of the normalized law; None: the paper's
        )
        k = len(gamma)
        self._information = np.zeros((k, k))
        self._weighted = np.empty(k)
        self._outer = np.empty((k, k))
        self._decay, self._decay_dt = 1.0, -1.0
        self._elapsed = 0.0
        self._rate: float | None = 0.0

    def update(self, psi: np.ndarray, dt: float, adapted_s: float | None = None) -> None:
        """Age the window by ``dt`` s and add ``psi`` for ``adapted_s`` s (default ``dt``): 0 for a
        sample that ends a gap, which adapts nothing. The hold-off and a freeze count: the plant
        is excited then as ever (what the amplitude search sizes), and the verdict that reads the
        rate is judged only while the observer adapts."""
        weighted = self._weighted
        np.multiply(self._sqrt_gamma, psi, out=weighted)
        norm = float(weighted @ weighted)  # psi Gamma psi^T
        if not (math.isfinite(norm) and dt > 0):
            return  # a diverging estimate is the observer's to report, not a measure of excitation
        weight = dt if adapted_s is None else adapted_s
        if self._normalization is not None:
            max_rate, floor = self._normalization
            weight *= max_rate / (floor + norm)
        if dt != self._decay_dt:
            self._decay, self._decay_dt = math.exp(-dt / self.window_s), dt
        self._information *= self._decay
        np.outer(weighted, weighted, out=self._outer)
        self._outer *= weight
        self._information += self._outer
        self._elapsed += dt
        self._rate = None

    @property
    def rate(self) -> float:
        """Slowest adaptation rate over the window, 1/s (0 before any sample or with Gamma = 0)."""
        if self._rate is None:
            # the exponential window's weight so far: window_s once it is full
            mass = self.window_s * (1.0 - math.exp(-self._elapsed / self.window_s))
            eigenvalues = np.linalg.eigvalsh(self._information / mass) if mass > 0 else np.zeros(1)
            self._rate = max(0.0, float(eigenvalues[0]))
        return self._rate


@dataclass(frozen=True)
class ConvergenceSettings:
    settle_window_s: float = 10.0
    tolerance: float = 0.01  # relative band of every estimate over the window
    min_time_constants: float = 3.0
    floor: float = 1e-3  # absolute scale below which a parameter counts as zero


class ConvergenceMonitor:
    """Verdict on the estimates, fed at a fixed rate (``record_every_s``) from the loop."""

    def __init__(
        self, settings: ConvergenceSettings, adapting: bool, record_every_s: float = 0.1
    ) -> None:
        self.settings = settings
        self.adapting = adapting
        self.record_every_s = record_every_s
        # the recorded estimates, a ring: a judgement reads the window as one array, oldest first
        self._capacity = max(2, int(settings.settle_window_s / record_every_s) + 1)
        self._times = np.zeros(self._capacity)
        self._values: np.ndarray | None = None  # (capacity, k), once the first estimate is in
        self._recorded = 0  # estimates in the ring (at most capacity)
        self._next = 0  # the ring's row the next estimate takes
        self._next_record = -math.inf
        self.verdict: Verdict = "warming up" if adapting else "no adaptation"
        self.spread: np.ndarray | None = None
        self.window_mean: np.ndarray | None = None
        self.converged_since: float | None = None

    def update(self, t: float, theta_hat: np.ndarray, rate: float) -> Verdict:
        if not self.adapting:
            return self.verdict
        if t < self._next_record:
            return self.verdict  # judged at the recording rate: nothing new to judge in between
        if self._values is None:
            self._values = np.zeros((self._capacity, len(theta_hat)))
        self._times[self._next] = t
        self._values[self._next] = theta_hat
        self._next = (self._next + 1) % self._capacity
        self._recorded = min(self._recorded + 1, self._capacity)
        self._next_record = t + self.record_every_s
        verdict = self._judge(t, rate)
        if verdict == "converged" and self.converged_since is None:
            self.converged_since = t
        elif verdict != "converged":
            self.converged_since = None
        self.verdict = verdict
        return verdict

    def _judge(self, t: float, rate: float) -> Verdict:
        s = self.settings
        full = self._recorded == self._capacity
        oldest = self._next if full else 0
        if self._values is None or t - self._times[oldest] < s.settle_window_s - 1e-9:
            return "warming up"
        values = (
            np.concatenate((self._values[oldest:], self._values[:oldest]))
            if full
            else self._values[: self._recorded]
        )
        self.window_mean = values.mean(axis=0)
        scale = np.maximum(np.abs(self.window_mean), s.floor)
        self.spread = (values.max(axis=0) - values.min(axis=0)) / scale
        if rate * s.settle_window_s < s.min_time_constants:
            return "insufficient excitation"
        return "converged" if bool(np.all(self.spread <= s.tolerance)) else "settling"
