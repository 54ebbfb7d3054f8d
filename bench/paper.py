"""The paper's scenarios at 100 Hz: the figures of the README's reproduction table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pieso_hil.config import ScenarioConfig, load_config
from pieso_hil.offline.simulate import run_scenario, summarise

PAPER = Path("configs/paper")


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.1f} s"


def main(quick: bool = False) -> dict[str, Any]:
    results: dict[str, Any] = {}
    print("Paper scenarios, discrete PIESO at 100 Hz (pieso-hil simulate configs/paper/NAME.yaml)")
    print(f"  {'scenario':<20} {'T':>7} {'t5':>9} {'t1':>9} {'error at T':>11}  theta_hat(T)")
    for path in sorted(PAPER.glob("*.yaml"))[: 1 if quick else None]:
        config = load_config(path, ScenarioConfig)
        result = summarise(run_scenario(config))
        del result["trajectory"]
        results[path.stem] = result
        final = ", ".join(f"{v:.4g}" for v in result["theta_hat_final"])
        print(
            f"  {path.stem:<20} {config.simulation.duration_s:>5.0f} s {_seconds(result['t5']):>9} {_seconds(result['t1']):>9}"
            f" {result['relative_error_final']:>10.3%}  [{final}]"
        )
    return results
