"""Configuration: YAML into frozen dataclasses, validated once, every error with its path."""

from .load import load_config, loads_config, validate_data
from .model import (AcousticsConfig, Config, FreqStudyConfig, GeometryConfig, GroupConfig,
                    InteriorMicConfig, PrimaryConfig, SimulateConfig)
from .schema import to_plain

__all__ = ["AcousticsConfig", "Config", "FreqStudyConfig", "GeometryConfig", "GroupConfig",
           "InteriorMicConfig", "PrimaryConfig", "SimulateConfig", "load_config",
           "loads_config", "to_plain", "validate_data"]
