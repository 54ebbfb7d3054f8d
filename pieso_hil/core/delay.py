"""A measured input delay: parallel observers for L = 0..N ticks, the one with the smallest residual.

A sample that reaches the host L ticks late ends an interval over which the drive held the command
sent L ticks before the newest. :class:`DelaySearch` runs one observer per L on the same samples
(so the one it keeps has seen every sample with the right pairing) and, after ``decide_after_s``,
compares the L by the residual of a least-squares fit of the measured acceleration (the encoder
position's second difference, free of any observer's filter lag) around each change of the input::

    (p[k+1] - 2 p[k] + p[k-1]) / dt^2  ~  c0 + c1 (k - s) + c2 (k - s)^2 + b (u[k-L] + u[k+1-L]) / 2

over the samples k near each input change s (a polynomial of its own per change, one b for all),
with ``u[j]`` the command held over the interval ending at sample j when L = 0. A wrong L moves
the acceleration's jump ``b du`` by |L - L_true| ticks and the fit misses it there. The local
polynomial takes what is slow against a few ticks (the link's resonance, friction, the velocity
terms): fitted over the whole record instead, the resonance dominates the residual and the
minimum lands a tick short of the truth. Inputs without steps (a multisine) fall back to that
whole-record fit.

It decides on evidence, not on a clock: from ``decide_after_s`` on, every ``decide_after_s / 4`` s
of samples, until the best L's residual is at least :data:`MIN_CONTRAST` below the runner-up's.
A drive whose steps do not move it (stiction under a small first amplitude, ``amplitude: auto``)
shows no acceleration jump at any L: the residuals are then equal to within a few per cent, and
picking their minimum picked noise (the delay wrong in 5 of 8 seeds of the realistic drive with
twice its friction, 2026-12-24). Pure math: no clock, no CAN.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pieso_hil.core.observer import PIESO

__all__ = ["DelaySearch", "step_fit_residuals"]

# samples each side of an input step in its fit (a few ticks: short against the 4 Hz resonance
# of a compliant link, long enough for its polynomial)
STEP_HALF_WINDOW = 6
# fewer input steps than this in the record: the whole-record fit instead
MIN_INPUT_STEPS = 5
# an input that changes at more than this share of samples is not steps (a multisine)
MAX_STEP_FRACTION = 0.2
# the best L's RMS residual must be this far below the runner-up's (1 - best / runner-up). At the
# first check (20 s), 8 seeds each: the realistic drive 0.30 to 0.53 (fixed amplitude) and 0.06 to
# 0.16 (amplitude: auto, its first steps small), all right; with twice its friction under
# amplitude: auto, held by stiction, 0.000 to 0.024, wrong in 5 of 8 (2026-12-24)
MIN_CONTRAST = 0.05
# undecided: the fits keep at most this many decide_after_s of the newest samples
RECORD_DECIDE_TIMES = 4


class DelaySearch:
    """Observers for every input delay ``0..max_ticks``; :attr:`found` once the samples since
    ``warmup_s`` tell the delays apart (checked from ``decide_after_s`` on)."""

    def __init__(
        self,
        make_observer: Callable[[], PIESO],
        max_ticks: int,
        decide_after_s: float,
        warmup_s: float,
    ) -> None:
        if max_ticks < 1:
            raise ValueError(f"delay search needs max_ticks >= 1, got {max_ticks}")
        if not 0 <= warmup_s < decide_after_s:
            raise ValueError(
                f"delay search: need 0 <= warmup_s < decide_after_s, got {warmup_s}, {decide_after_s}"
            )
        self.observers = [make_observer() for _ in range(max_ticks + 1)]
        self.max_ticks = max_ticks
        self.decide_after_s = float(decide_after_s)
        self.warmup_s = float(warmup_s)
        self._positions: list[float] = []
        self._commands: list[
            float
        ] = []  # the newest command sent before each sample (L = 0's input)
        self._time = 0.0
        self._dt = 0.0
        self._residuals: dict[int, float] = {}
        self._next_check = self.decide_after_s
        self.checks = 0  # fits made: one at decide_after_s, then one every decide_after_s / 4
        self.decided_at_s: float | None = None
        self.found: int | None = None

    def update(self, position: float, sent: Sequence[float], dt: float) -> int | None:
        """One sample for every observer; ``sent`` holds the newest command at each sample period,
        newest last (the period before's is ``sent[-2]``). Returns the delay once decided, else
        None."""
        if self.found is not None:
            return self.found
        count = len(sent)
        for ticks, observer in enumerate(self.observers):
            observer.step(position, sent[count - 1 - ticks] if count > ticks else 0.0, dt)
        self._time += dt
        self._dt = dt
        if self._time > self.warmup_s:
            self._positions.append(position)
            self._commands.append(sent[-1] if count else 0.0)
        if self._time >= self._next_check:
            self._residuals = self._fit_residuals()
            self.checks += 1
            self._next_check += 0.25 * self.decide_after_s
            if self.contrast >= MIN_CONTRAST:
                self.found = min(self._residuals, key=self._residuals.__getitem__)
                self.decided_at_s = self._time
                self._positions, self._commands = [], []
            else:  # the delay is constant: the newest samples are the evidence that can still come
                keep = int(RECORD_DECIDE_TIMES * self.decide_after_s / dt)
                del self._positions[:-keep], self._commands[:-keep]
        return self.found

    @property
    def contrast(self) -> float:
        """``1 - best / runner-up`` of the last fit's RMS residuals (0 before it, or when they
        cannot be told apart)."""
        ordered = sorted(self._residuals.values())
        if len(ordered) < 2 or not ordered[1] > 0:
            return 0.0
        return 1.0 - ordered[0] / ordered[1]

    def _fit_residuals(self) -> dict[int, float]:
        """RMS residual (rad/s^2) of the acceleration fit for every L."""
        return step_fit_residuals(
            np.asarray(self._positions),
            np.asarray(self._commands),
            self._dt,
            range(self.max_ticks + 1),
        )

    @property
    def residuals(self) -> dict[int, float]:
        """Each delay's RMS residual of the acceleration fit, rad/s^2 (the last check's evidence; empty before the first)."""
        return dict(self._residuals)

    def as_dict(self) -> dict[str, object]:
        return {
            "found_ticks": self.found,
            "searched": [0, self.max_ticks],
            "decide_after_s": self.decide_after_s,
            "decided_at_s": self.decided_at_s,
            "checks": self.checks,
            "contrast": self.contrast,
            "min_contrast": MIN_CONTRAST,
            "rms_residual_rad_s2": self.residuals,
        }


def step_fit_residuals(
    p: np.ndarray, c: np.ndarray, dt: float, lags: Sequence[int], steps_only: bool = False
) -> dict[int, float]:
    """RMS residual (rad/s^2) of the acceleration fit (the module's docstring) for each lag in
    ``lags`` (ticks; negative: the input acts before ``c`` says): positions ``p`` (rad) and the
    input ``c[j]`` held over the interval ending at sample ``j``; empty for too short a record,
    and with ``steps_only`` for one without enough input steps (no whole-record fallback)."""
    lags = list(lags)
    late, early = max(0, max(lags)), max(0, -min(lags))
    if len(p) < late + early + 10:
        return {}
    acceleration = np.zeros_like(p)
    acceleration[1:-1] = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / dt**2
    steps = _input_steps(c, len(p), late + early)
    if len(steps) < MIN_INPUT_STEPS:
        return {} if steps_only else _fit_whole_record(p, c, acceleration, dt, lags)
    # every step's window has the same offsets: one basis, and the samples as a (steps, w) array
    offsets = np.arange(-STEP_HALF_WINDOW - early, STEP_HALF_WINDOW + late)
    window = np.asarray(steps)[:, None] + offsets
    scaled = offsets / STEP_HALF_WINDOW
    basis, _ = np.linalg.qr(np.column_stack([np.ones_like(scaled), scaled, scaled**2]))

    def detrended(values: np.ndarray) -> np.ndarray:
        return (values - (values @ basis) @ basis.T).ravel()

    y = detrended(acceleration[window])
    out = {}
    for ticks in lags:
        x = detrended(0.5 * (c[window - ticks] + c[window + 1 - ticks]))
        gain = float(x @ y / (x @ x)) if x @ x > 0 else 0.0
        out[ticks] = float(np.sqrt(np.mean((y - gain * x) ** 2)))
    return out


def _input_steps(c: np.ndarray, count: int, margin: int) -> list[int]:
    """Samples s whose interval's input differs from the one before, ``margin`` ticks and a step
    window clear of both ends; none when the input changes at most samples (no steps to time)."""
    change = np.abs(np.diff(c))
    steps = np.flatnonzero(change > 1e-9 * (1.0 + np.abs(c).max())) + 1
    if len(steps) > MAX_STEP_FRACTION * count:
        return []
    low = STEP_HALF_WINDOW + margin + 1
    high = count - STEP_HALF_WINDOW - margin - 1
    return [int(s) for s in steps if low <= s < high]


def _fit_whole_record(
    p: np.ndarray, c: np.ndarray, acceleration: np.ndarray, dt: float, lags: Sequence[int]
) -> dict[int, float]:
    """The fallback without steps: ``b u_L + d v + q + f tanh(v / 0.05)`` over every sample."""
    late, early = max(0, max(lags)), max(0, -min(lags))
    k = np.arange(late + 1, len(p) - 1 - early)  # samples with every input and both neighbours
    velocity = (p[k + 1] - p[k - 1]) / (2.0 * dt)
    out = {}
    for ticks in lags:
        u = 0.5 * (c[k - ticks] + c[k + 1 - ticks])
        x = np.column_stack([u, velocity, np.ones_like(u), np.tanh(velocity / 0.05)])
        beta, *_ = np.linalg.lstsq(x, acceleration[k], rcond=None)
        r = acceleration[k] - x @ beta
        out[ticks] = float(np.sqrt(np.mean(r**2)))
    return out
