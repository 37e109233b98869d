"""The one error root of bpc-rt, and its branches.

Every error a user can cause is one of these; the CLI prints
``Type: message`` and exits 1 (traceback only with ``-v``).
"""


class BpcError(Exception):
    """Root of every bpc-rt error a user can cause."""


class ConfigError(BpcError):
    """A configuration file is wrong. ``errors`` lists every problem found."""

    def __init__(self, errors, source=None):
        if isinstance(errors, str):
            errors = [errors]
        self.errors = list(errors)
        self.source = source
        head = f"{source}: " if source else ""
        if len(self.errors) == 1:
            msg = head + self.errors[0]
        else:
            msg = head + f"{len(self.errors)} errors\n" + "\n".join(
                f"  {e}" for e in self.errors)
        super().__init__(msg)


class DeviceError(BpcError):
    """The audio device or the audio server refused or failed."""


class PathModelError(BpcError):
    """A secondary-path model (file or array) does not fit the run."""


class SafetyTrip(BpcError):
    """The safety layer stopped the run (divergence, NaN, over-level)."""


class GroupingError(BpcError):
    """A grouping of sub-controllers that cannot converge (a negative margin)."""
