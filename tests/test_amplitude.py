"""Excitation that finds its amplitude (pieso_hil/core/amplitude.py, ``excitation.amplitude: auto``)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.amplitude import AmplitudeSearch, AmplitudeSearchSettings
from pieso_hil.offline.emulated import identify_offline
from pieso_hil.runtime.documents import identified_document
from sim.config import load_emulator_config
from tests.conftest import CONFIGS, run_cli

SETTINGS = AmplitudeSearchSettings(start=0.1, limit=2.0, target_rate_per_s=0.15, interval_s=10.0)


def _drive(search: AmplitudeSearch, rates: list[float], guards: list[int] | None = None) -> None:
    """One decision an interval with the rate measured over it (and the guard's count then)."""
    guards = guards or [0] * len(rates)
    for i, (rate, guard) in enumerate(zip(rates, guards)):
        search.update(SETTINGS.interval_s * (i + 1), rate, guard)


def test_it_grows_each_interval_until_the_rate_reaches_its_target() -> None:
    search = AmplitudeSearch(SETTINGS)
    assert search.update(0.0, 0.0, 0) == 0.1 and search.update(9.99, 0.0, 0) == 0.1
    _drive(search, [0.01, 0.05, 0.16, 0.5])
    assert search.amplitude == pytest.approx(0.4) and search.state == "reached"
    assert search.reached_at_s == 30.0
    assert [step["why"] for step in search.steps] == [
        "start",
        "grow",
        "grow",
        "the excitation rate reached its target",
    ]


def test_it_never_exceeds_the_limit() -> None:
    search = AmplitudeSearch(SETTINGS)
    _drive(search, [0.01 * (i + 1) for i in range(10)])
    assert search.amplitude == 2.0 and search.state == "limit"
    assert max(step["amplitude"] for step in search.steps) == 2.0


def test_past_the_rate_s_peak_it_steps_back_and_within_noise_it_keeps_the_larger() -> None:
    fell = AmplitudeSearch(SETTINGS)
    _drive(fell, [0.02, 0.06, 0.04])  # 0.1 -> 0.2 -> 0.4, and at 0.4 the rate fell by a third
    assert fell.amplitude == pytest.approx(0.2) and fell.state == "peak"
    flat = AmplitudeSearch(SETTINGS)
    _drive(flat, [0.02, 0.06, 0.062])  # within 10 %: no gain, the larger input kept
    assert flat.amplitude == pytest.approx(0.4) and flat.state == "peak"


def test_two_guard_turns_in_an_interval_back_it_off_and_cap_it() -> None:
    search = AmplitudeSearch(SETTINGS)
    _drive(search, [0.01, 0.02, 0.03])  # 0.8
    assert search.amplitude == pytest.approx(0.8)
    search.update(31.0, 0.03, 1)  # one turn: a random walk's drift
    assert search.amplitude == pytest.approx(0.8)
    search.update(32.0, 0.03, 2)
    assert search.amplitude == pytest.approx(0.56) and search.state == "guard"
    for t in range(33, 200):
        search.update(float(t), 0.01, 2)
    assert search.amplitude == pytest.approx(0.56)  # no growth above the backed-off level


def test_remote_control_holds_the_amplitude_it_sets() -> None:
    search = AmplitudeSearch(SETTINGS)
    search.hold(5.0, 0.3)
    _drive(search, [0.01, 0.02])
    assert search.amplitude == 0.3 and search.state == "held"


def test_settings_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"start must be in \(0, limit 2\]"):
        AmplitudeSearchSettings(start=3.0, limit=2.0, target_rate_per_s=0.1)
    with pytest.raises(ValueError, match="growth"):
        AmplitudeSearchSettings(start=0.1, limit=2.0, target_rate_per_s=0.1, growth=1.0)


def _auto(**auto: object) -> dict:
    document = load_config(CONFIGS / "pme1r_demo.yaml", RunConfig).model_dump(mode="json")
    document["excitation"] |= {"amplitude": "auto", "auto_amplitude": auto}
    return document


def test_the_run_config_fills_the_defaults_from_its_own_sections() -> None:
    config = RunConfig.model_validate(_auto())
    settings = config.amplitude_search()
    ident = config.identification
    assert settings.start == pytest.approx(0.05 * config.safety.max_command)
    assert settings.limit == config.safety.max_command
    assert settings.target_rate_per_s == pytest.approx(
        1.5 * ident.min_time_constants / ident.settle_window_s
    )
    assert settings.interval_s == ident.pe_window_s
    with pytest.raises(ValidationError, match=r"excitation.auto_amplitude.growth"):
        RunConfig.model_validate(_auto(growth=0.5))


def test_a_start_above_max_command_is_exit_3_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(_auto(start=5.0)))
    done = run_cli("run", str(path), "--duration", "1", "--out", str(tmp_path / "runs"))
    assert done.returncode == 3, done.stderr
    assert done.stderr.strip().count("\n") == 0
    assert "excitation.auto_amplitude.start: 5 V exceeds safety.max_command 2 V" in done.stderr
    assert not (tmp_path / "runs").exists()


def test_on_the_demo_plant_it_starts_small_grows_and_identifies() -> None:
    """The exact emulator in simulated time, seed 4: 0.1 V, then 0.2, then 0.4 V where the rate
    reaches its target; the command never above safety.max_command; the steps in the document."""
    config = RunConfig.model_validate(_auto() | {"duration_s": 50})
    emulator = load_emulator_config(CONFIGS / "emulator" / "pme1r_demo.yaml")
    result = identify_offline(config, emulator.plant, 50.0, seed=4)
    search = result.pipeline.amplitude_search
    assert search is not None and search.state == "reached"
    amplitudes = [step["amplitude"] for step in search.steps]
    assert amplitudes[0] == pytest.approx(0.1) and amplitudes == sorted(amplitudes)
    assert max(amplitudes) <= config.safety.max_command
    assert result.relative_error() < 0.05
    ident = result.pipeline.identification
    document = identified_document(config, ident, ident.observer.regressor, validation=False)
    assert document["excitation"]["amplitude_search"]["state"] == "reached"


def test_the_search_s_clock_runs_only_while_the_axis_is_excited() -> None:
    """A round-robin axis resting: no decision falls in its rest, the first one after it comes a
    full interval of excitation later."""
    from pieso_hil.runtime.wiring import build_pipeline

    pipeline = build_pipeline(RunConfig.model_validate(_auto()))
    search = pipeline.amplitude_search
    assert search is not None
    pipeline.observe(0.0, 0.0, 0.0, None)
    pipeline.resting = True
    for k in range(1, 3001):  # 30 s at rest
        assert pipeline.decide(0.01 * k, 0.0, 0.0) == 0.0
    pipeline.resting = False
    for k in range(3001, 3001 + 999):  # 9.99 s excited: no decision yet
        pipeline.decide(0.01 * k, 0.0, 0.0)
    assert len(search.steps) == 1
    for k in range(4000, 4003):
        pipeline.decide(0.01 * k, 0.0, 0.0)
    assert len(search.steps) == 2 and search.steps[-1]["t_s"] == pytest.approx(10.0, abs=0.02)
