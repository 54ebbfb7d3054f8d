"""Real drives (docs/real-drives.md): the friction model, the model check and its error rates.

Offline and seeded: the service's pipeline (:func:`pieso_hil.offline.emulated.identify_offline`)
on the emulator's physics with :mod:`sim.nonideal`'s effects, in simulated time.

- the realistic emulator (configs/emulator/pme1r_realistic.yaml) identified with the friction model
  (configs/pme1r_realistic.yaml): b, d, q and f_c against the truth at 60 s, per seed;
- the same plant with the plain model: is the friction flagged?
- the model check's false-alarm rate on the exact emulator (the demo) and its detection rate for
  Coulomb friction of 5 % of the acceleration range (b * excitation amplitude);
- beside ``theta_hat``, the confidence window's two least-squares fits (the observer's band,
  ``theta_ls``, and the low band, ``theta_low_band``), on the realistic emulator and on the same
  plant with its link 100 times stiffer: where the rigid model's error comes from.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.model_check import check_identification
from pieso_hil.offline.emulated import identify_offline
from pieso_hil.runtime.model_report import model_check_settings
from sim.config import load_emulator_config
from sim.nonideal import NonIdealConfig

ROOT = Path(__file__).resolve().parents[1]
REALISTIC = ROOT / "configs" / "pme1r_realistic.yaml"
DEMO = ROOT / "configs" / "pme1r_demo.yaml"


def _config(
    path: Path,
    seed: int,
    plain: bool = False,
    auto_delay: bool = False,
    auto_amplitude: bool = False,
) -> RunConfig:
    document = load_config(path, RunConfig).model_dump(mode="json")
    document["excitation"]["seed"] = seed
    if plain:
        document["observer"]["friction"] = None
    if auto_delay:
        document["observer"]["input_delay_ticks"] = "auto"
    if auto_amplitude:
        document["excitation"]["amplitude"] = "auto"
    return RunConfig.model_validate(document)  # validated as a file would be


def one_run(case: str, seed: int, seconds: float) -> dict[str, Any]:
    """One seeded offline run of ``case``: realistic (the friction model, the automatic delay),
    realistic_plain, realistic_auto_amplitude (and the automatic delay), exact or friction_5pct."""
    if case.startswith("realistic"):
        emulator = load_emulator_config(ROOT / "configs" / "emulator" / "pme1r_realistic.yaml")
        config = _config(
            REALISTIC,
            seed,
            plain=case == "realistic_plain",
            auto_delay=case in ("realistic", "realistic_auto_amplitude", "realistic_stiff_link"),
            auto_amplitude=case == "realistic_auto_amplitude",
        )
        params, nonideal = emulator.plant, emulator.nonideal
        if case == "realistic_stiff_link":  # the link's resonance far above the observer's band
            params = params.model_copy(update={"link_stiffness": 100 * params.link_stiffness})
    else:
        emulator = load_emulator_config(ROOT / "configs" / "emulator" / "pme1r_demo.yaml")
        config = _config(DEMO, seed)
        params, nonideal = emulator.plant, NonIdealConfig()
        if case == "friction_5pct":
            b = params.rigid_parameters()[0]
            amplitude = config.excitation.amplitude
            assert amplitude != "auto"
            level = 0.05 * b * amplitude  # rad/s^2
            nonideal = NonIdealConfig(coulomb_nm=level * params.total_inertia)
    result = identify_offline(config, params, seconds, seed=seed, nonideal=nonideal)
    ident = result.pipeline.identification
    check = check_identification(
        ident,
        ident.observer.regressor,
        config.observer.model_regressor(),
        config.drive.sample_period_s,
        model_check_settings(config),
    )
    truth = list(result.theta_true)
    if config.observer.friction is not None:
        truth.append(nonideal.friction_level(params.total_inertia)[0])
    theta = ident.reported_theta  # the identified parameters (the low band's fit, if configured)

    def relative(values: Any) -> list[float] | None:
        if values is None:
            return None
        return [abs(float(v) - t) / abs(t) for v, t in zip(values, truth)]

    errors = relative(theta)
    fit = ident.confidence.intervals if ident.confidence is not None else None
    pipeline = result.pipeline
    search = pipeline.amplitude_search
    return {
        "delay_found": None if pipeline.delay_search is None else pipeline.delay_search.found,
        "delay_true": nonideal.delay_ticks,
        "converged_since_s": ident.converged_since,
        "amplitude_search": None if search is None else search.as_dict(),
        "case": case,
        "seed": seed,
        "theta": [float(v) for v in theta],
        "estimate": ident.estimate_source,
        "relative_errors_theta_hat": relative(result.theta_hat[-1]),
        "truth": truth,
        "relative_errors": errors,
        "relative_errors_theta_ls": relative(None if fit is None else fit.theta_ls),
        "relative_errors_theta_low_band": relative(None if fit is None else fit.theta_low),
        "verdict": check.verdict,
        "findings": [f.term for f in check.findings],
        "sign_share": check.tested.get("sign(x2)"),
        "diverged": result.diverged_at is not None,
    }


#: the estimates compared: the observer's, and the confidence window's two least-squares fits
ESTIMATES = {
    "identified": "relative_errors",
    "theta_hat": "relative_errors_theta_hat",
    "theta_ls": "relative_errors_theta_ls",
    "theta_low_band": "relative_errors_theta_low_band",
}


def _summary(runs: list[dict[str, Any]], key: str, names: list[str]) -> dict[str, Any]:
    """Median and worst relative error (%) of each parameter over ``runs`` for the estimate ``key``."""
    errors = np.array([run[key] for run in runs if run[key] is not None])
    if errors.size == 0:
        return {name: {"median_percent": None, "worst_percent": None} for name in names}
    return {
        name: {
            "median_percent": float(100 * np.median(errors[:, i])),
            "worst_percent": float(100 * errors[:, i].max()),
        }
        for i, name in enumerate(names)
    }


def _percent(value: float | None) -> str:
    return "    -" if value is None else f"{value:5.2f}"


def main(
    seeds: int = 8,
    rate_seeds: int = 20,
    seconds: float = 60.0,
    workers: int = 2,
    amplitude_seconds: float = 180.0,
) -> dict[str, Any]:
    jobs = [("realistic", s, seconds) for s in range(1, seeds + 1)]
    jobs += [("realistic_plain", s, seconds) for s in range(1, seeds + 1)]
    jobs += [("realistic_auto_amplitude", s, amplitude_seconds) for s in range(1, seeds + 1)]
    jobs += [("realistic_stiff_link", s, seconds) for s in range(1, seeds + 1)]
    jobs += [("exact", s, seconds) for s in range(1, rate_seeds + 1)]
    jobs += [("friction_5pct", s, seconds) for s in range(1, rate_seeds + 1)]
    with ProcessPoolExecutor(workers) as pool:
        runs = list(pool.map(one_run, *zip(*jobs)))
    by_case: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        by_case.setdefault(run["case"], []).append(run)
    realistic = by_case["realistic"]
    names = ["b", "d", "q", "f_c"]
    window_fits = {
        case: {estimate: _summary(by_case[case], key, names) for estimate, key in ESTIMATES.items()}
        for case in ("realistic", "realistic_stiff_link")
    }
    figures: dict[str, Any] = {
        "seconds": seconds,
        "window_fits": window_fits,
        "friction_model": window_fits["realistic"]["identified"],  # the reported estimates
        "delay_found_exactly": sum(run["delay_found"] == run["delay_true"] for run in realistic),
        "delay_found": [run["delay_found"] for run in realistic],
        "auto_amplitude": {
            "seconds": amplitude_seconds,
            "converged_since_s": [
                run["converged_since_s"] for run in by_case["realistic_auto_amplitude"]
            ],
            "amplitude": [
                run["amplitude_search"]["amplitude"] for run in by_case["realistic_auto_amplitude"]
            ],
            "state": [
                run["amplitude_search"]["state"] for run in by_case["realistic_auto_amplitude"]
            ],
        },
        "friction_model_mismatch_flags": sum(
            run["verdict"] == "model mismatch" for run in realistic
        ),
        "plain_model_friction_flagged": sum(
            "sign(x2)" in run["findings"] for run in by_case["realistic_plain"]
        ),
        "seeds": seeds,
        "false_alarms_exact": sum(run["verdict"] == "model mismatch" for run in by_case["exact"]),
        "detected_friction_5pct": sum(
            "sign(x2)" in run["findings"] for run in by_case["friction_5pct"]
        ),
        "rate_seeds": rate_seeds,
        "runs": runs,
    }
    print(f"real drives ({seconds:g} s, offline, seeded):")
    print(
        "  realistic emulator, friction model, input_delay_ticks auto: the identified parameters' relative error, median / worst of",
        seeds,
    )
    for name in names:
        entry = figures["friction_model"][name]
        print(f"    {name:<4} {entry['median_percent']:6.2f} % / {entry['worst_percent']:6.2f} %")
    print(
        f"  input_delay_ticks auto: found exactly in {figures['delay_found_exactly']} of {seeds}"
        f" (found {figures['delay_found']}, truth {realistic[0]['delay_true']})"
    )
    print(
        "  the same runs' estimates, relative error median / worst (%): the link as shipped"
        " (15 Nm/rad, antiresonance 2.5 Hz) and 100 times stiffer"
    )
    for case, label in (("realistic", "shipped link"), ("realistic_stiff_link", "stiff link")):
        for estimate, rows in figures["window_fits"][case].items():
            line = "  ".join(
                f"{n} {_percent(rows[n]['median_percent'])}/{_percent(rows[n]['worst_percent'])}"
                for n in names
            )
            print(f"    {label:<12} {estimate:<15} {line}")
    auto = figures["auto_amplitude"]
    shown = ["-" if t is None else f"{t:.0f}" for t in auto["converged_since_s"]]
    print(
        f"  excitation.amplitude auto, {amplitude_seconds:g} s: converged at {', '.join(shown)} s;"
        f" amplitude {', '.join(f'{a:.3g}' for a in auto['amplitude'])} V"
        f" ({', '.join(auto['state'])})"
    )
    print(
        f"  friction model: model mismatch in {figures['friction_model_mismatch_flags']} of {seeds}"
    )
    print(
        f"  plain model on the realistic emulator: friction flagged in {figures['plain_model_friction_flagged']} of {seeds}"
    )
    print(
        f"  model check, exact emulator: false alarms in {figures['false_alarms_exact']} of {rate_seeds}"
    )
    print(
        f"  model check, Coulomb friction 5 % of the acceleration range: detected in {figures['detected_friction_5pct']} of {rate_seeds}"
    )
    return figures


def report(seed: int = 8, seconds: float = 60.0) -> str:
    """The model check of a plain-model run on the realistic emulator: identified.yaml's section
    (YAML) and the lines the CLI prints for it (docs/real-drives.md)."""
    import yaml

    from pieso_hil.runtime.documents import identified_document
    from pieso_hil.runtime.model_report import summary_lines

    emulator = load_emulator_config(ROOT / "configs" / "emulator" / "pme1r_realistic.yaml")
    config = _config(REALISTIC, seed, plain=True)
    result = identify_offline(
        config, emulator.plant, seconds, seed=seed, nonideal=emulator.nonideal
    )
    ident = result.pipeline.identification
    truth = tuple(float(v) for v in result.theta_true)
    document = identified_document(config, ident, ident.observer.regressor, truth, validation=False)
    shown = {
        "model": document["model"],
        "verdict": document["verdict"],
        "model_check": document["model_check"],
    }
    return yaml.safe_dump(shown, sort_keys=False) + "\n" + "\n".join(summary_lines(document))


if __name__ == "__main__":
    import sys

    print(report()) if sys.argv[1:] == ["--report"] else main()
