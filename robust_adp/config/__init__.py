"""Study configs: TOML files validated at the boundary and built into closed loops."""

from ._build import build_loop, build_settings, ideal_weights
from ._load import ConfigError, apply_overrides, load_config, read_raw, validate
from ._schema import ArmStudyConfig, StudyConfig, VesselStudyConfig

__all__ = [
    "ArmStudyConfig",
    "VesselStudyConfig",
    "ConfigError",
    "StudyConfig",
    "apply_overrides",
    "build_loop",
    "build_settings",
    "ideal_weights",
    "load_config",
    "read_raw",
    "validate",
]
