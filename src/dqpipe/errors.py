"""The one exception type users see: a one-line message that names the fix."""


class DqpipeError(Exception):
    """A user-facing error. Its message is one line and says how to fix the problem.

    Stage entry points catch it, print ``error: <message>`` and exit with status 2,
    so a user never sees a traceback for bad input, missing assets or no network.
    """


class ConfigError(DqpipeError):
    """A bad value in ``params.yaml`` (or a ``-S`` override)."""


class AssetError(DqpipeError):
    """A missing, unreachable or corrupt asset."""


class RunStopped(Exception):
    """A training stage stopped on request (SIGTERM or Ctrl-C) after saving a checkpoint: not an error, but not
    a finished stage either. Stage entry points print its one line and exit with status 130."""
