"""The one error root of bpc-rt, its branches, and the exit codes of the command.

Every error a user can cause is one of these; the CLI prints ``Type: message``
and exits with the error's code (traceback only with ``-v``). :data:`EXIT_CODES`
is the one table of the codes: the systemd unit's ``RestartPreventExitStatus=``
and ``docs/service.md`` copy it (a test holds them to it).
"""

#: exit code -> (name, meaning, whether the unit restarts on it)
EXIT_CODES = {
    0: ("ok", "the run finished, or a signal stopped it cleanly (whatever its outcome: "
              "the report and the status carry it)", False),
    1: ("config", "a configuration, paths file or state-directory error: a person must "
                  "mend something; restarting cannot", False),
    2: ("usage", "a command-line usage error", False),
    3: ("safety", "the safety layer stopped the run (repeated trips, divergence)", False),
    4: ("not-saved", "the run ended but could not save its results (disk full, read-only)",
        False),
    5: ("device", "the audio device or server is unavailable or failed (it may come "
                  "back: restarted, within the unit's start limit)", True),
    6: ("degrading", "the run ended worse than its best and falling (a path that changed, "
                     "a loudspeaker wired backwards): a person must look", False),
    70: ("software", "an unexpected error, a bug (a traceback in the log)", True),
}
EXIT_OK, EXIT_CONFIG, EXIT_USAGE, EXIT_SAFETY, EXIT_NOT_SAVED, EXIT_DEVICE = 0, 1, 2, 3, 4, 5
EXIT_DEGRADING = 6
EXIT_SOFTWARE = 70


class BpcError(Exception):
    """Root of every bpc-rt error a user can cause."""

    exit_code = EXIT_CONFIG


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

    exit_code = EXIT_DEVICE


class PathModelError(BpcError):
    """A secondary-path model (file or array) does not fit the run."""


class SafetyTrip(BpcError):
    """The safety layer stopped the run (divergence, NaN, over-level)."""

    exit_code = EXIT_SAFETY


class Degrading(BpcError):
    """The run ended worse than its best, the error rising."""

    exit_code = EXIT_DEGRADING


class NotSaved(BpcError):
    """The run ended, but some of its results could not be written."""

    exit_code = EXIT_NOT_SAVED


class Stopped(BpcError):
    """A signal stopped the run before it had a result: a clean stop (exit 0)."""

    exit_code = EXIT_OK


class GroupingError(BpcError):
    """A grouping of sub-controllers that cannot converge (a negative margin)."""
