"""Accuracy and convergence against the peers, on the same recorded data in the same run.

For each seed and link (flexible, stiff) the emulator's physics is driven once by the demo's step
excitation (its position guard reads the measurements, not any estimate), and every method then
identifies from the same samples:

- ``pieso_paper``: the PIESO with the paper's gradient law and Table 5's gains (bandwidth 5);
- ``pieso_default``: the PIESO as the service runs it (configs/pme1r_demo.yaml);
- ``rls``: recursive least squares with forgetting 0.999 on a low-pass filtered difference of the
  measured velocity, regressor [u, v, 1] filtered alike (MATLAB's recursiveLS, padasip's RLS);
- ``svf_rls``: recursive least squares (no forgetting) on state-variable-filtered input and measured
  position, ``F = (2 / (s + 2))^3`` (LSSVF, online; ``bench.ct_methods.svf_rls``);
- ``srivc``: the simplified refined instrumental variable method for continuous-time models (Young
  and Garnier; CONTSID's standard) on the measured position, batch on the first 10, 30, 60 s and on
  the whole record (``bench.ct_methods.srivc``);
- ``oracle``: batch least squares on the true, noiseless motor velocity and its central-difference
  acceleration (no measurement noise; what is left is the difference's error and, on the flexible
  link, the model's: SRIVC and SVF-LS, which weight the band below the resonance, can end closer);
- ``eso``: the plain ESO (Gamma = 0), for the state estimate only.

Final 95 % intervals, where a method has them: the service's PIESO (``pieso_hil.core.confidence``,
batch-means HAC plus the band model-error term), SVF-LS (``sigma^2 P``) and SRIVC
(``sigma^2 [sum zeta zeta^T]^-1``); ``run`` counts the seeds whose interval holds each true value.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.ct_methods import CtEstimate, covers, relative_half_width, srivc, svf_rls
from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.excitation import Excitation, ExcitationSettings
from pieso_hil.core.formula import compile_vector
from pieso_hil.core.observer import PIESO, ObserverDiverged
from pieso_hil.core.validation import validate_model
from pieso_hil.runtime.wiring import build_pipeline
from sim.config import load_emulator_config
from sim.pme1r import PME1RPhysics

CHECKPOINTS_S = (10.0, 30.0, 60.0, 120.0)
DT = 0.01
# rad/s, the state-variable filter's corner for LSSVF and SRIVC's first iteration: the textbook
# rule puts it at or just above the plant's band (|d| = 1.5 rad/s here); of 2, 3, 5 and 10 rad/s,
# 2 was the most accurate on both links (10, the PIESO's bandwidth, let the 4 Hz resonance in:
# 1.7-2.1 % at 120 s on the flexible link, seeds 0 and 1)
SVF_BANDWIDTH = 2.0
SVF_ORDER = 3  # filter order above the model's 2: p^2 F y has no direct term of the measurement


@dataclass
class Recording:
    t: np.ndarray
    u_held: np.ndarray  # input held over the interval ending at t[j]
    position: np.ndarray  # measured (quantised)
    velocity: np.ndarray  # measured (noisy)
    true_velocity: np.ndarray
    theta_true: np.ndarray


def record(link: str, seed: int, seconds: float, noiseless: bool = False) -> Recording:
    """The demo's excitation on the emulator's physics; ``noiseless``: no velocity noise and a
    2^22-count encoder (1.5e-6 rad), for tests of the methods themselves."""
    params = load_emulator_config("configs/emulator/pme1r.yaml").plant
    if link == "stiff":
        params = params.model_copy(update={"link_stiffness": 1e4})
    if noiseless:
        params = params.model_copy(update={"velocity_noise": 0.0, "encoder_lines": 1 << 20})
    physics = PME1RPhysics(params, seed=seed)
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    exc = config.excitation
    excitation = Excitation(
        ExcitationSettings(
            amplitude=exc.amplitude,
            dwell_s=tuple(exc.dwell_s),
            seed=seed,
            position_window=tuple(exc.position_window),
        )
    )
    steps = int(round(seconds / DT))
    t = np.arange(steps + 1) * DT
    u_held, position, velocity, true_velocity = (np.zeros(steps + 1) for _ in range(4))
    position[0], velocity[0] = physics.measure()
    u = excitation.next(0.0, position[0], velocity[0])
    for j in range(1, steps + 1):
        physics.advance(u, DT)
        u_held[j] = u
        position[j], velocity[j] = physics.measure()
        true_velocity[j] = physics.state.motor_velocity
        u = excitation.next(t[j], position[j], velocity[j])
    return Recording(
        t, u_held, position, velocity, true_velocity, np.asarray(physics.rigid_parameters())
    )


def _errors(theta_hat: np.ndarray, rec: Recording) -> dict[str, Any]:
    error = np.linalg.norm(theta_hat - rec.theta_true, axis=1) / np.linalg.norm(rec.theta_true)
    error = np.where(np.isfinite(error), error, np.inf)  # a diverged estimate is never "within 5 %"
    at = {
        f"error_at_{int(s)}s": float(error[min(len(error) - 1, int(round(s / DT)))])
        for s in CHECKPOINTS_S
        if s <= rec.t[-1] + 1e-9
    }
    above = np.flatnonzero(error >= 0.05)
    t5 = (
        0.0
        if above.size == 0
        else (None if above[-1] == len(error) - 1 else float(rec.t[above[-1] + 1]))
    )
    return at | {"t5_s": t5, "final": theta_hat[-1].tolist()}


def _fit(rec: Recording, theta: np.ndarray, window_s: float = 20.0) -> float | None:
    start = max(0, len(rec.t) - int(window_s / DT) - 1)
    regressor = compile_vector(["u", "x2", "1"], 2, "psi")
    result = validate_model(
        regressor,
        2,
        0.0,
        theta,
        rec.t[start:] - rec.t[start],
        rec.u_held[start:],
        rec.position[start:],
        rec.velocity[start:],
        [rec.position[start], rec.velocity[start]],
    )
    return result["velocity_fit_percent"]


def pieso(
    rec: Recording, law: str, bandwidth: float | None = None, gamma_zero: bool = False
) -> dict[str, Any]:
    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    update: dict[str, Any] = {}
    if law == "gradient":
        update = {"adaptation": "gradient", "bandwidth": 5.0}
    if gamma_zero:
        update["gamma"] = 0.0
    config = config.model_copy(update={"observer": config.observer.model_copy(update=update)})
    pipeline = build_pipeline(config)
    observer: PIESO = pipeline.identification.observer
    thetas = np.zeros((len(rec.t), 3))
    x2_hat = np.zeros(len(rec.t))
    diverged = False
    pipeline.observe(0.0, rec.position[0], rec.velocity[0], None)
    with np.errstate(all="ignore"):
        for j in range(1, len(rec.t)):
            pipeline.sent(rec.u_held[j])
            try:
                pipeline.observe(rec.t[j], rec.position[j], rec.velocity[j], DT)
            except ObserverDiverged:
                diverged = True
                thetas[j:] = np.nan
                x2_hat[j:] = np.nan
                break
            thetas[j] = observer._theta
            x2_hat[j] = observer._z[1]
    result = _errors(thetas, rec) | {"diverged": diverged}
    last = rec.t >= rec.t[-1] - 60.0
    result["velocity_rms_error"] = (
        None if diverged else float(np.sqrt(np.mean((x2_hat[last] - rec.true_velocity[last]) ** 2)))
    )
    result["fit_percent"] = None if diverged else _fit(rec, thetas[-1])
    intervals = pipeline.identification.confidence
    fit = None if intervals is None or diverged else intervals.intervals
    if fit is not None:
        half_width = fit.half_width_at(thetas[-1])
        result |= _interval_figures(thetas[-1], half_width, rec.theta_true)
    return result


def _interval_figures(
    theta: np.ndarray, half_width: np.ndarray, theta_true: np.ndarray, suffix: str = ""
) -> dict[str, Any]:
    """Whether the final interval holds each true parameter, and its size ``||h|| / ||theta||``."""
    estimate = CtEstimate(theta, half_width, 0.95, 0.0, np.zeros((3, 3)))
    return {
        "covers" + suffix: covers(estimate, theta_true).tolist(),
        "relative_half_width" + suffix: relative_half_width(estimate, theta_true),
    }


def svf(rec: Recording) -> dict[str, Any]:
    """Recursive LSSVF on the measured position (online), its ``sigma^2 P`` interval at the end."""
    estimate = svf_rls(rec.u_held, rec.position, DT, SVF_BANDWIDTH, SVF_ORDER)
    assert estimate.history is not None
    result = _errors(estimate.history, rec) | {
        "diverged": not bool(np.all(np.isfinite(estimate.theta)))
    }
    result["fit_percent"] = _fit(rec, estimate.theta)
    if estimate.hac_half_width is not None:
        hac = estimate.hac_half_width
        result |= _interval_figures(estimate.theta, hac, rec.theta_true, "_hac")
    return result | _interval_figures(estimate.theta, estimate.half_width, rec.theta_true)


def refined_iv(rec: Recording) -> dict[str, Any]:
    """SRIVC on the measured position: batch on the first ``s`` s for each checkpoint, and on all."""
    result: dict[str, Any] = {}
    for s in CHECKPOINTS_S:
        if s < rec.t[-1] - 1e-9:
            n = int(round(s / DT)) + 1
            early = srivc(rec.u_held[:n], rec.position[:n], DT, SVF_BANDWIDTH)
            result[f"error_at_{int(s)}s"] = _relative_error(early.theta, rec.theta_true)
    estimate = srivc(rec.u_held, rec.position, DT, SVF_BANDWIDTH)
    final = _relative_error(estimate.theta, rec.theta_true)
    result[f"error_at_{int(round(rec.t[-1]))}s"] = final
    result |= {
        "final": estimate.theta.tolist(),
        "final_error": final,
        "iterations": estimate.iterations,
        "fit_percent": _fit(rec, estimate.theta),
    }
    return result | _interval_figures(estimate.theta, estimate.half_width, rec.theta_true)


def _relative_error(theta: np.ndarray, theta_true: np.ndarray) -> float:
    error = float(np.linalg.norm(theta - theta_true) / np.linalg.norm(theta_true))
    return error if math.isfinite(error) else math.inf


def rls(rec: Recording, forgetting: float = 0.999, cutoff_hz: float = 5.0) -> dict[str, Any]:
    """RLS on a = b u + d v + q, both sides through the same first-order low-pass."""
    alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * DT)
    theta = np.zeros(3)
    covariance = np.eye(3) * 1e3
    filtered = np.zeros(4)  # u, v, 1, a
    thetas = np.zeros((len(rec.t), 3))
    for j in range(1, len(rec.t)):
        raw = np.array(
            [rec.u_held[j], rec.velocity[j], 1.0, (rec.velocity[j] - rec.velocity[j - 1]) / DT]
        )
        filtered += alpha * (raw - filtered)
        phi, target = filtered[:3], filtered[3]
        gain = covariance @ phi / (forgetting + phi @ covariance @ phi)
        theta = theta + gain * (target - phi @ theta)
        covariance = (covariance - np.outer(gain, phi @ covariance)) / forgetting
        thetas[j] = theta
    result = _errors(thetas, rec) | {"diverged": not bool(np.all(np.isfinite(thetas)))}
    result["fit_percent"] = _fit(rec, thetas[-1])
    return result


def oracle(rec: Recording) -> dict[str, Any]:
    """Batch least squares on the true motor velocity and its (central-difference) acceleration."""
    v = rec.true_velocity
    acceleration = (v[2:] - v[:-2]) / (2 * DT)
    # the input held over the interval around sample j: the mean of the two adjacent held inputs
    u = 0.5 * (rec.u_held[1:-1] + rec.u_held[2:])
    phi = np.column_stack([u, v[1:-1], np.ones_like(u)])
    theta, *_ = np.linalg.lstsq(phi, acceleration, rcond=None)
    error = float(np.linalg.norm(theta - rec.theta_true) / np.linalg.norm(rec.theta_true))
    return {"final_error": error, "final": theta.tolist(), "fit_percent": _fit(rec, theta)}


def _summary(values: list[float | None]) -> dict[str, float | None]:
    clean = [v for v in values if v is not None and not math.isnan(v)]
    if not clean:
        return {"median": None, "min": None, "max": None, "count": 0}
    return {
        "median": statistics.median(clean),
        "min": min(clean),
        "max": max(clean),
        "count": len(clean),
    }


def run(
    seeds: int = 8, seconds: float = 120.0, links: tuple[str, ...] = ("flexible", "stiff")
) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for link in links:
        per_method: dict[str, list[dict[str, Any]]] = {
            "pieso_paper": [],
            "pieso_default": [],
            "rls": [],
            "svf_rls": [],
            "srivc": [],
            "oracle": [],
            "eso": [],
        }
        for seed in range(seeds):
            rec = record(link, seed, seconds)
            per_method["pieso_paper"].append(pieso(rec, "gradient"))
            per_method["pieso_default"].append(pieso(rec, "normalized"))
            per_method["rls"].append(rls(rec))
            per_method["svf_rls"].append(svf(rec))
            per_method["srivc"].append(refined_iv(rec))
            per_method["oracle"].append(oracle(rec))
            per_method["eso"].append(pieso(rec, "normalized", gamma_zero=True))
        table: dict[str, Any] = {}
        for method, runs in per_method.items():
            keys = sorted(
                {
                    k
                    for r in runs
                    for k, v in r.items()
                    if (isinstance(v, (int, float)) and not isinstance(v, bool)) or v is None
                }
                - {"final"}
            )
            table[method] = {key: _summary([r.get(key) for r in runs]) for key in keys}
            table[method]["divergences"] = sum(bool(r.get("diverged")) for r in runs)
            for suffix in ("", "_hac"):
                with_interval = [r["covers" + suffix] for r in runs if "covers" + suffix in r]
                if with_interval:
                    # share of seeds whose final 95 % interval holds each true parameter (b, d, q)
                    table[method]["coverage" + suffix] = np.mean(with_interval, axis=0).tolist()
                    table[method]["intervals" + suffix] = len(with_interval)
        results[link] = table
    return results


def _cell(summary: dict[str, Any] | None, percent: bool = True) -> str:
    if not summary or summary.get("median") is None:
        return "-"
    if not math.isfinite(summary["median"]):
        return "diverged"
    scale, unit = (100.0, "%") if percent else (1.0, "")
    median, low, high = (_number(summary[k] * scale) for k in ("median", "min", "max"))
    return f"{median}{unit} [{low}, {high}]"


def _number(value: float) -> str:
    """Two decimals; two significant digits below 0.1 (the in-class errors reach 1e-5 %)."""
    if not math.isfinite(value) or abs(value) >= 0.1 or value == 0.0:
        return f"{value:.2f}"
    if abs(value) >= 1e-3:
        return np.format_float_positional(value, precision=2, unique=False, fractional=False)
    return f"{value:.1e}"


def bandwidth_sweep(
    seeds: int = 8,
    seconds: float = 120.0,
    bandwidths: tuple[float, ...] = (2.0, 5.0, 10.0),
    link: str = "flexible",
) -> dict[float, dict[str, float | None]]:
    """SVF-LS's final error for each filter corner ``bandwidths`` (rad/s): median, min, max."""
    errors: dict[float, list[float | None]] = {lam: [] for lam in bandwidths}
    for seed in range(seeds):
        rec = record(link, seed, seconds)
        for lam in bandwidths:
            theta = svf_rls(rec.u_held, rec.position, DT, lam, SVF_ORDER).theta
            errors[lam].append(_relative_error(theta, rec.theta_true))
    return {lam: _summary(values) for lam, values in errors.items()}


LABELS = {
    "pieso_paper": "PIESO, paper's law",
    "pieso_default": "PIESO, service",
    "rls": "RLS, filt. diff.",
    "svf_rls": "SVF-LS (online)",
    "srivc": "SRIVC (batch)",
    "oracle": "oracle (batch)",
}


def main(seeds: int = 8, seconds: float = 120.0) -> dict[str, Any]:
    """Run every method on ``seeds`` recordings of ``seconds`` s per link; print the tables."""
    results = run(seeds, seconds)
    print(
        f"Accuracy against the peers: emulator physics offline, {seeds} step sequences, {seconds:g} s; median [min, max]"
    )
    checkpoints = [s for s in CHECKPOINTS_S if s <= seconds]
    for link, table in results.items():
        print(f"  {link} link: ||theta_tilde|| / ||theta|| (SRIVC: batch on the first T s)")
        header = "".join(f"{f'at {int(s)} s':>28}" for s in checkpoints)
        print(f"    {'method':<20}{header}{'t5 (s)':>24}{'div':>4}{'fit %':>7}")
        for method in ("pieso_paper", "pieso_default", "rls", "svf_rls", "srivc"):
            row = table[method]
            cells = "".join(f"{_cell(row.get(f'error_at_{int(s)}s')):>28}" for s in checkpoints)
            t5 = "" if method == "srivc" else _cell(row.get("t5_s", {}), False)
            fit = row.get("fit_percent", {})
            print(
                f"    {LABELS[method]:<20}{cells}{t5:>24}{row['divergences']:>4}{(fit.get('median') or float('nan')):>7.1f}"
            )
        oracle_row = table["oracle"]
        print(
            f"    {LABELS['oracle']:<20}{'final ' + _cell(oracle_row['final_error']):>{28 * len(checkpoints)}}{'':>24}{'':>4}{(oracle_row['fit_percent'].get('median') or float('nan')):>7.1f}"
        )
        print(
            "    final 95 % intervals: share of seeds holding the true b, d, q; median ||h|| / ||theta||"
        )
        for method, suffix, label in (
            ("pieso_default", "", "PIESO, HAC + model"),
            ("svf_rls", "", "SVF-LS, sigma^2 P"),
            ("svf_rls", "_hac", "SVF-LS, HAC"),
            ("srivc", "", "SRIVC, sigma^2 Pz"),
        ):
            row = table[method]
            if "coverage" + suffix not in row:
                print(f"      {label:<20} no interval yet")
                continue
            coverage = row["coverage" + suffix]
            share = "  ".join(f"{p} {c * 100:5.1f} %" for p, c in zip("bdq", coverage))
            size = row["relative_half_width" + suffix]
            print(
                f"      {label:<20} {share}   of {row['intervals' + suffix]}   ||h||/||theta|| {_cell(size)}"
            )
        for method in ("eso", "pieso_default", "pieso_paper"):
            v = table[method].get("velocity_rms_error", {})
            if v.get("median") is not None:
                print(
                    f"    velocity estimate RMS error, last 60 s, {method:<14} {v['median']:.4f} rad/s [{v['min']:.4f}, {v['max']:.4f}]"
                )
    return results
