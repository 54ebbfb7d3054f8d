"""Pydantic models of the YAML configs; every error names its field and the allowed range.

One module a section: :mod:`.base` (strict models, loading), :mod:`.scenario` (``pieso-hil
simulate``), :mod:`.drive`, :mod:`.observer`, :mod:`.identification`, :mod:`.excitation` and :mod:`.run`
(the run config and its drives).
"""

from __future__ import annotations

from pieso_hil.config.base import (
    Finite,
    Formula,
    NonNegative,
    Positive,
    StrictModel,
    load_config,
    settings_of,
)
from pieso_hil.config.drive import DriveConfig, ProtocolName
from pieso_hil.config.excitation import AutoAmplitudeConfig, ExcitationConfig
from pieso_hil.config.identification import (
    DerivedQuantityConfig,
    IdentificationConfig,
    ModelCheckConfig,
)
from pieso_hil.config.observer import FrictionConfig, RunObserverConfig, with_friction
from pieso_hil.config.run import (
    AXIS_SECTIONS,
    AxisConfig,
    ControlConfig,
    EmulatorRef,
    LoopConfig,
    RealtimeConfig,
    ResultsConfig,
    RunConfig,
    SafetyConfig,
    SinksConfig,
)
from pieso_hil.config.scenario import ObserverConfig, PlantConfig, ScenarioConfig, SimulationConfig

__all__ = [
    "AXIS_SECTIONS",
    "AutoAmplitudeConfig",
    "AxisConfig",
    "ControlConfig",
    "DerivedQuantityConfig",
    "DriveConfig",
    "EmulatorRef",
    "ExcitationConfig",
    "Finite",
    "Formula",
    "FrictionConfig",
    "IdentificationConfig",
    "LoopConfig",
    "ModelCheckConfig",
    "NonNegative",
    "ObserverConfig",
    "PlantConfig",
    "Positive",
    "ProtocolName",
    "RealtimeConfig",
    "ResultsConfig",
    "RunConfig",
    "RunObserverConfig",
    "SafetyConfig",
    "ScenarioConfig",
    "SimulationConfig",
    "SinksConfig",
    "StrictModel",
    "load_config",
    "settings_of",
    "with_friction",
]
