"""Does the model fit? The fitted model's residual tested against terms that are not in it.

The observer's acceleration estimate ``b u + psi theta_hat + delta_hat`` (paper, eq. 39) over a
window of recent samples is fitted by the model's own regressor with parameters fixed over the
window (``theta_hat`` moves to absorb what is missing, so ``delta_hat`` alone would hide it); the
residual of that fit is the fitted model's, and each candidate term is added in turn:

    share = (RSS_model - RSS_model+term) / RSS_model     (partial R^2: the residual it explains)

fitted on block means (a missing term is slow; the residual's noise and any resonance are fast)
and tested by an F test on them. A spectral peak of the residual (a resonance) is the second test:
the share of its power within a narrow band. A term is reported when its share reaches
``min_share``, its p-value is below ``alpha`` and its RMS is at least ``min_effect`` of the model's
acceleration RMS; the verdict is then "model mismatch", with the config line that adds the term.

Pure math on arrays: no config objects, no clock, no files.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

# the F distribution's survival function: scipy.stats is slow to import
from scipy.special import fdtrc

__all__ = ["CANDIDATES", "Candidate", "Finding", "ModelCheck", "ModelCheckSettings", "check_model"]

ModelCheckVerdict = Literal["fits", "model mismatch", "not enough data"]


@dataclass(frozen=True)
class Candidate:
    """A term that real drives have and the model may lack: ``columns(x1, x2)`` -> (N, p)."""

    name: str
    meaning: str
    columns: Callable[[np.ndarray, np.ndarray], np.ndarray]
    config_line: str


def _stack(*columns: np.ndarray) -> np.ndarray:
    return np.column_stack(columns)


CANDIDATES: tuple[Candidate, ...] = (
    Candidate(
        "sign(x2)",
        "Coulomb friction",
        lambda x1, x2: _stack(np.tanh(x2 / 0.05)),
        "observer: {friction: {kind: coulomb}}",
    ),
    Candidate(
        "x1",
        "a spring or position-dependent load",
        lambda x1, x2: _stack(x1),
        'observer.regressor: append "x1"',
    ),
    Candidate(
        "sin/cos(x1)",
        "gravity or cogging (one period per motor revolution)",
        lambda x1, x2: _stack(np.sin(x1), np.cos(x1)),
        'observer.regressor: append "sin(x1)", "cos(x1)"',
    ),
    Candidate(
        "|x2| x2",
        "quadratic drag",
        lambda x1, x2: _stack(np.abs(x2) * x2),
        'observer.regressor: append "abs(x2)*x2"',
    ),
)


@dataclass(frozen=True)
class ModelCheckSettings:
    min_share: float = 0.01  # of the residual's sum of squares a term must explain
    alpha: float = 1e-3  # significance of the F test
    min_samples: int = 1000  # 10 s at 100 Hz: a judgement on less is noise
    min_velocity_spread: float = 0.5  # rad/s: below it, sign and drag terms are not identifiable
    min_effect: float = 0.015  # a term's RMS, as a fraction of the model's acceleration RMS
    block_s: float = 0.2  # s: the terms are fitted on block means this long
    resonance_min_share: float = 0.2  # of the residual's power within +-2 bins of the peak
    resonance_min_effect: float = (
        0.1  # the peak's RMS, as a fraction of the model's acceleration RMS
    )
    resonance_min_hz: float = (
        2.0  # below it, a peak is the excitation's own rhythm (steps, the guard)
    )


@dataclass(frozen=True)
class Finding:
    term: str
    meaning: str
    share: float  # of the residual explained, 0..1
    p_value: float
    config_line: str
    coefficient: tuple[float, ...] = ()  # the term's fitted gain(s), rad/s^2 per unit of the term
    frequency_hz: float | None = None

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "term": self.term,
            "meaning": self.meaning,
            "share_percent": round(100.0 * self.share, 2),
            "p_value": float(self.p_value),
            "add": self.config_line,
        }
        if self.coefficient:
            out["coefficient"] = [float(c) for c in self.coefficient]
        if self.frequency_hz is not None:
            out["frequency_hz"] = float(self.frequency_hz)
        return out


@dataclass(frozen=True)
class ModelCheck:
    verdict: ModelCheckVerdict
    samples: int
    findings: tuple[Finding, ...] = ()
    tested: dict[str, float] = field(default_factory=dict)  # every term's share, 0..1

    def as_dict(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict,
            "samples": self.samples,
            "findings": [f.as_dict() for f in self.findings],
            "tested_share_percent": {
                n: round(100.0 * v, 2) for n, v in self.tested.items() if not n.endswith(" effect")
            },
            # each term's RMS as a percentage of the model's acceleration RMS
            "size_percent_of_acceleration": {
                n.removesuffix(" effect"): round(100.0 * v, 2)
                for n, v in self.tested.items()
                if n.endswith(" effect")
            },
        }


def _rss(x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    r = y - x @ beta
    return float(r @ r), beta


def _blocks(values: np.ndarray, length: int) -> np.ndarray:
    """Means over consecutive blocks of ``length`` samples (the tail that does not fill one dropped)."""
    count = len(values) // length
    return values[: count * length].reshape(count, length, *values.shape[1:]).mean(axis=1)


def check_model(
    psi: np.ndarray,
    x1: np.ndarray,
    x2: np.ndarray,
    acceleration: np.ndarray,
    sample_period_s: float,
    acceleration_scale: float,
    settings: ModelCheckSettings = ModelCheckSettings(),
    exclude: Sequence[str] = (),
) -> ModelCheck:
    """Fit ``acceleration`` (N samples of x_n', rad/s^2) on the model's regressor rows ``psi`` (N, k),
    then test its residual against :data:`CANDIDATES` (not those in ``exclude``) and a spectral peak.

    ``x1``, ``x2``: the state estimates (rad, rad/s). ``acceleration_scale``: the RMS of what the
    model explains (rad/s^2), against which a term's size is judged. The terms are fitted on block
    means of ``block_s``: a missing term is slow where the residual's noise and any resonance are
    fast, and block means are close to independent, so the F test's degrees of freedom are honest.
    """
    finite = (
        np.isfinite(acceleration)
        & np.all(np.isfinite(psi), axis=1)
        & np.isfinite(x1)
        & np.isfinite(x2)
    )
    psi, x1, x2, y = psi[finite], x1[finite], x2[finite], acceleration[finite]
    n = len(y)
    length = max(1, round(settings.block_s / sample_period_s))
    if n < settings.min_samples or n // length < 10:
        return ModelCheck("not enough data", n)
    base = psi[:, np.any(psi != 0.0, axis=0)] if psi.size else np.zeros((n, 0))
    if not np.any(np.all(base == base[:1], axis=0)):
        base = np.column_stack([base, np.ones(n)])
    y_blocks, base_blocks = _blocks(y, length), _blocks(base, length)
    rss0, beta0 = _rss(base_blocks, y_blocks)
    if not rss0 > 0:
        return ModelCheck("fits", n)
    count = len(y_blocks)
    findings: list[Finding] = []
    tested: dict[str, float] = {}
    moving = float(np.std(x2)) >= settings.min_velocity_spread
    for candidate in CANDIDATES:
        if candidate.name in exclude or (candidate.name in ("sign(x2)", "|x2| x2") and not moving):
            continue
        extra = candidate.columns(x1, x2)
        rss1, beta1 = _rss(np.column_stack([base_blocks, _blocks(extra, length)]), y_blocks)
        share = max(0.0, (rss0 - rss1) / rss0)
        tested[candidate.name] = share
        p = extra.shape[1]
        dof = count - base.shape[1] - p
        if dof <= 1:
            continue
        f_stat = (share / p) / max((1.0 - share) / dof, 1e-300)
        p_value = float(fdtrc(p, dof, f_stat))
        coefficient = beta1[base.shape[1] :]
        effect = float(np.sqrt(np.mean((extra @ coefficient) ** 2)))  # rad/s^2, RMS of the term
        tested[candidate.name + " effect"] = (
            effect / acceleration_scale if acceleration_scale > 0 else math.inf
        )
        if (
            share >= settings.min_share
            and p_value < settings.alpha
            and effect >= settings.min_effect * acceleration_scale
        ):
            findings.append(
                Finding(
                    candidate.name,
                    candidate.meaning,
                    share,
                    p_value,
                    candidate.config_line,
                    tuple(float(c) for c in coefficient),
                )
            )
    resonance = _spectral_peak(y - base @ beta0, sample_period_s, settings)
    if resonance is not None:
        frequency, share, rms = resonance
        tested["resonance"] = share
        tested["resonance effect"] = (
            rms / acceleration_scale if acceleration_scale > 0 else math.inf
        )
        if (
            share >= settings.resonance_min_share
            and rms >= settings.resonance_min_effect * acceleration_scale
        ):
            findings.append(
                Finding(
                    "resonance",
                    f"a resonance near {frequency:.2f} Hz (a compliant link): not a term the rigid model can take",
                    share,
                    float("nan"),
                    "identify below it: observer.bandwidth lower, excitation slower (dwell_s longer)",
                    frequency_hz=frequency,
                )
            )
    findings.sort(key=lambda f: -f.share)
    return ModelCheck("model mismatch" if findings else "fits", n, tuple(findings), tested)


def _spectral_peak(
    residual: np.ndarray, sample_period_s: float, settings: ModelCheckSettings
) -> tuple[float, float, float] | None:
    """``(frequency_hz, share of the power within +-2 bins, RMS there)`` of the residual's largest peak."""
    from scipy import signal  # here: a slow import the CLI's start need not pay

    segment = min(len(residual), 512)
    if segment < 64:
        return None
    frequency, power = signal.welch(
        residual, fs=1.0 / sample_period_s, nperseg=segment, detrend="constant"
    )
    usable = frequency >= settings.resonance_min_hz
    if not np.any(usable) or not power.sum() > 0:
        return None
    index = int(np.argmax(np.where(usable, power, -np.inf)))
    band = power[max(0, index - 2) : index + 3].sum()
    share = float(band / power.sum())
    return float(frequency[index]), share, float(np.std(residual)) * math.sqrt(share)


def excluded_terms(formulas: Sequence[object]) -> tuple[str, ...]:
    """The candidates a regressor (its formula texts) already has."""
    text = " ".join(str(f).replace(" ", "") for f in formulas)
    out = []
    if "tanh(x2" in text or "sign(x2" in text:
        out.append("sign(x2)")
    if any(str(f).strip() == "x1" for f in formulas):
        out.append("x1")
    if "sin(x1)" in text or "cos(x1)" in text:
        out.append("sin/cos(x1)")
    if "abs(x2)" in text:
        out.append("|x2| x2")
    return tuple(out)


def check_identification(
    identification: Any,
    regressor: Callable[[float, Sequence[float], float], Sequence[float]],
    formulas: Sequence[object],
    sample_period_s: float,
    settings: ModelCheckSettings = ModelCheckSettings(),
) -> ModelCheck:
    """:func:`check_model` over an :class:`~pieso_hil.core.pipeline.Identification`'s recent window."""
    rows = identification.window_rows()
    observer = identification.observer
    order = observer.settings.order
    if len(rows) < 2 or order < 2:
        return ModelCheck("not enough data", len(rows))
    rows = rows[1:]  # the first row may be the run's start, before any step
    offset = observer.t - float(
        rows[-1, 0]
    )  # the observer's clock starts at 0 where the drive's does not
    x = rows[:, 4 : 4 + order]
    psi = np.array(
        [regressor(t + offset, xi, u) for t, xi, u in zip(rows[:, 0], x, rows[:, 1])], dtype=float
    )
    theta = rows[:, 5 + order :]
    # the observer's acceleration estimate: what the model explained at each sample plus delta_hat;
    # refitted below with parameters fixed over the window (theta_hat itself moves to absorb a
    # missing term, so delta_hat alone hides it)
    explained = observer.settings.input_gain * rows[:, 1] + np.einsum("ij,ij->i", psi, theta)
    acceleration = explained + rows[:, 4 + order]
    scale = float(np.sqrt(np.mean(explained**2)))
    return check_model(
        psi,
        x[:, 0],
        x[:, 1],
        acceleration,
        sample_period_s,
        scale,
        settings,
        excluded_terms(formulas),
    )
