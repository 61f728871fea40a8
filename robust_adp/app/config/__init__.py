"""Configs: TOML tables built into Modules through the component registries."""

from ...engine import MetricSettings, SimulationSettings
from ._build import (
    REGISTRIES,
    Study,
    build_component,
    build_module,
    build_study,
    kinds,
    load_config,
)
from ._docstrings import key_meanings
from ._load import ConfigError, apply_overrides, load_toml, read_raw

__all__ = [
    "REGISTRIES",
    "ConfigError",
    "MetricSettings",
    "SimulationSettings",
    "Study",
    "apply_overrides",
    "build_component",
    "build_module",
    "build_study",
    "key_meanings",
    "kinds",
    "load_config",
    "load_toml",
    "read_raw",
]
