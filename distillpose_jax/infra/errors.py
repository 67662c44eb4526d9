"""The one base class of the errors a user can fix (a bad file, flag, config or environment).

``cli.common.run`` prints any ``UserError`` as one line, ``error: <message>``, and exits 2; everything else
is a bug and keeps its traceback. Each layer raises its own subclass (``DatasetError``, ``ConfigError``,
``WorkdirError``, ``LocalizeError``, ``WeightImportError``, ``DistributedSetupError``), so library callers can
catch one kind or all of them. ``LocalizeError`` lives here because every inference module raises it (and
``deploy.onnx`` must not import ``inference.model``); ``distillpose_jax.inference`` exports it.
``DatasetError`` lives here because the reader and its cameras (``data.sevenscenes``, ``data.cameras``) both
raise it; ``distillpose_jax.data`` exports it.
"""

import sys
from pathlib import Path


class UserError(ValueError):
    """A problem with what the user gave; its message names the file, flag or variable and the problem."""


class LocalizeError(UserError):
    """Bad query, database or model combination; the message says which and why."""


class DatasetError(UserError):
    """A dataset file is missing or malformed; the message names the file."""


class ConfigError(UserError):
    """A bad setting (config file, ``--set``, flag); lives here so that each config group's own ``check`` (in
    ``data.mining``, ``data.synthetic``) raises it without importing ``config``."""


class WorkdirError(ConfigError):
    """A workdir that cannot serve this command: another stage or config, other data, locked, or damaged."""


def check_range(group: str, obj, ints: dict = (), floats: dict = ()) -> None:
    """One line for the first field of ``obj`` out of its range: ``ints`` / ``floats`` map a field name to
    (low, high), either None for unbounded; floats must also be finite. ``group`` names the config group."""
    import math

    for names, kind in ((ints, "an integer"), (floats, "a finite number")):
        for name, (lo, hi) in dict(names).items():
            v = getattr(obj, name)
            ok = (isinstance(v, int) and not isinstance(v, bool)) if kind == "an integer" else (
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))
            if not ok or (lo is not None and v < lo) or (hi is not None and v > hi):
                span = f"in [{lo:g}, {hi:g}]" if lo is not None and hi is not None else f">= {lo:g}" if lo is not None else f"<= {hi:g}"
                raise ConfigError(f"{group}.{name} must be {kind} {span}, got {v!r}")


def read_text_file(path) -> str:
    """A text file's contents as UTF-8; a file with other bytes is one ``DatasetError`` naming it and the line
    of the first byte that is not UTF-8 (a list or JSON file saved in another encoding, or a binary file)."""
    raw = Path(path).read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise DatasetError(f"{path}:{line}: not UTF-8 text (byte 0x{raw[e.start]:02x}); save it as UTF-8") from None


_said: set[str] = set()


def forget_notes() -> None:
    """Print every note again (a test, or a long-lived process starting a new job)."""
    _said.clear()


def note(line: str) -> None:
    """Print ``line`` to stderr once per process: a study mines the same scene for each of its fine-tunings, and
    the same note (an assumed depth, thresholds adapted to the scene) eleven times is noise."""
    if line not in _said:
        _said.add(line)
        print(line, file=sys.stderr)
