"""bpc-rt: real-time multichannel Boundary Pressure Control with a leaky FXLMS controller."""

__version__ = "0.1.0"

# the kernels first: their vector-width set-up must precede every numba function
from . import kernels  # noqa: E402, F401, I001
from .config import Config, load_config, loads_config  # noqa: E402
from .errors import BpcError, ConfigError, DeviceError, PathModelError, SafetyTrip  # noqa: E402
from .controller import BlockError, FxlmsController, warm_up, working_set_bytes  # noqa: E402
from .geometry import Geometry, build_geometry  # noqa: E402

__all__ = ["BlockError", "BpcError", "Config", "ConfigError", "DeviceError", "FxlmsController",
           "Geometry", "PathModelError", "SafetyTrip", "__version__", "build_geometry",
           "load_config", "loads_config", "warm_up", "working_set_bytes"]
