"""The one base class of the errors a user can fix (a bad file, flag, config or environment).

``cli.common.run`` prints any ``UserError`` as one line, ``error: <message>``, and exits 2; everything else
is a bug and keeps its traceback. Each layer raises its own subclass (``DatasetError``, ``ConfigError``,
``WorkdirError``, ``LocalizeError``, ``WeightImportError``, ``DistributedSetupError``), so library callers can
catch one kind or all of them. ``LocalizeError`` lives here because every inference module raises it (and
``inference.onnx`` must not import ``inference.model``); ``distillpose_jax.inference`` exports it.
"""


class UserError(ValueError):
    """A problem with what the user gave; its message names the file, flag or variable and the problem."""


class LocalizeError(UserError):
    """Bad query, database or model combination; the message says which and why."""
