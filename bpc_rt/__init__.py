"""bpc-rt: real-time multichannel Boundary Pressure Control with a leaky FXLMS controller."""

__version__ = "0.1.0"

from .config import Config, load_config, loads_config  # noqa: E402
from .errors import BpcError, ConfigError, DeviceError, PathModelError, SafetyTrip  # noqa: E402
from .geometry import Geometry, build_geometry  # noqa: E402

__all__ = ["BpcError", "Config", "ConfigError", "DeviceError", "Geometry", "PathModelError",
           "SafetyTrip", "__version__", "build_geometry", "load_config", "loads_config"]
