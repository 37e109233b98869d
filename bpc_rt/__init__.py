"""bpc-rt: real-time multichannel Boundary Pressure Control with a leaky FXLMS controller.

``import bpc_rt`` is light: the names below load their modules when first used
(PEP 562), so that a command that needs no kernel (status, devices, config
validate) never imports numba.
"""

from .errors import BpcError, ConfigError, DeviceError, PathModelError, SafetyTrip

__version__ = "0.1.0"

_LAZY = {
    "Config": "config", "load_config": "config", "loads_config": "config",
    "BlockError": "controller", "FxlmsController": "controller", "warm_up": "controller",
    "FdBlockController": "controller", "make_controller": "controller",
    "working_set_bytes": "controller",
    "Geometry": "geometry", "build_geometry": "geometry",
}

__all__ = ["BlockError", "BpcError", "Config", "ConfigError", "DeviceError", "FdBlockController",
           "FxlmsController", "Geometry", "PathModelError", "SafetyTrip", "__version__",
           "build_geometry", "load_config", "loads_config", "make_controller", "warm_up",
           "working_set_bytes"]


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'bpc_rt' has no attribute {name!r}")
    import importlib
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
