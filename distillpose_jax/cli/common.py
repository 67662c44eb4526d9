"""Shared command-line behaviour: user errors print one clear line instead of a traceback."""

from __future__ import annotations

import argparse
import dataclasses
import errno
import os
import signal
import sys
from pathlib import Path

from distillpose_jax.infra.atomic import check_output_folder, whole_folder  # noqa: F401 (the commands' folder outputs, named here too)
from distillpose_jax.workdir import read_run
from distillpose_jax.config import (
    Config,
    ConfigError,
    apply_overrides,
    load_config,
    shipped_config_names,
)
from distillpose_jax.data.resolve import load_scenes
from distillpose_jax.data.sevenscenes import data_fingerprint
from distillpose_jax.infra.errors import UserError
from distillpose_jax.infra.interrupt import deferring, request_stop, stop_requested

# Modules a command may find missing (the pyproject extras, and pycolmap where an install left it out): a command
# that needs one says how to install it, in one line.
OPTIONAL_MODULES = {"pycolmap": "pip install -e . (pycolmap is a dependency of the project)",
                    "onnxruntime": "pip install -e '.[export]'",
                    "jax2onnx": "pip install -e '.[export]'", "onnx": "pip install -e '.[export]'",
                    "torch": "pip install torch (only bin/convert-weights reads .pth files with it)"}


def run(main, argv=None) -> None:
    """Call ``main(argv)``; a user error prints ``error: <message>`` and exits 2, Ctrl-C exits 130."""
    # SIGTERM (a scheduler's preemption) ends a run like Ctrl-C: training writes its checkpoint first. Both go
    # through one handler, which a training step defers (``interrupt.deferred``): Python's own Ctrl-C handler
    # would raise between the step's return and the loop's hold of its donated state.
    previous = {s: signal.signal(s, _stop) for s in STOP_SIGNALS}
    hook = sys.unraisablehook
    sys.unraisablehook = _unraisable
    try:
        if stop_requested():  # a SIGTERM during start-up (recorded by ``distillpose_jax.cli``): no work begins
            raise KeyboardInterrupt
        main(argv)
        if stop_requested():  # a SIGTERM whose KeyboardInterrupt Python swallowed (in a __del__ or a GC callback)
            raise KeyboardInterrupt
    except UserError as e:  # every error a user can fix (distillpose_jax.infra.errors)
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except ModuleNotFoundError as e:
        top = (e.name or "").split(".")[0]
        if top not in OPTIONAL_MODULES:
            raise
        print(f"error: {top}: not installed; this command needs it: {OPTIONAL_MODULES[top]}", file=sys.stderr)
        sys.exit(2)
    except OSError as e:
        if e.errno not in WRITE_ERRNOS:
            raise
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    finally:
        sys.unraisablehook = hook
        for s, handler in previous.items():
            signal.signal(s, handler)


def _unraisable(args) -> None:
    """A stop signal's KeyboardInterrupt raised where Python can only print it (a garbage-collection callback, a
    ``__del__``) is recorded already (``_stop``) and ends the command at its next write or check: not printed as
    'Exception ignored ...'. Anything else is printed as Python does."""
    if args.exc_type is KeyboardInterrupt and stop_requested():
        return
    sys.__unraisablehook__(args)


WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EROFS, errno.EIO, errno.ENOTDIR,
                errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.ELOOP)
_HINTS = {errno.ENOSPC: "the disk is full; free space and run the command again",
          errno.EDQUOT: "the disk quota is used up; free space and run the command again",
          errno.EFBIG: "the file-size limit (ulimit -f) was reached",
          errno.ENOTDIR: "a folder on its path is a file",
          errno.EISDIR: "a folder stands where a file is to be written",
          errno.EEXIST: "a file stands where a folder is to be made"}


def os_error_line(e: OSError) -> str:
    """``<file>: <problem> (<what to do>)``: the file is the destination (``atomic`` names it), else the path
    the system call was given; the previous file of that name is intact (every writer is atomic)."""
    where = e.filename or getattr(e, "filename2", None) or "(unknown file)"
    hint = _HINTS.get(e.errno)
    return f"{where}: {e.strerror or os.strerror(e.errno)}" + (f" ({hint}; the previous file is unchanged)" if hint else "")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _stop(signum, frame):
    """SIGTERM's and Ctrl-C's handler (``STOP_SIGNALS``)."""
    request_stop()  # kept even if this raise lands where Python ignores exceptions; training checks it per step
    if not deferring():  # inside a training step it is raised after the step (``interrupt.deferred``)
        raise KeyboardInterrupt


def command(main):
    """The console-script entry point of a ``main(argv)``: ``[project.scripts]`` and ``bin/*`` call it."""
    return lambda argv=None: run(main, argv)


def check_output_file(path: str | None, flag: str) -> None:
    """Refuse, before any work, an output file that names a folder or lies under a file."""
    if not path:
        return
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: {flag} names a folder; give a file name")
    _check_parents(p, flag)


def check_not_an_input(outputs: dict, inputs) -> None:
    """Refuse, before any work, an output file that is one of the command's inputs (``--json photo.jpg`` would
    replace the photo): ``outputs`` flag -> path (None: not given)."""
    given = {Path(p).resolve(): str(p) for p in inputs if p}
    for flag, path in outputs.items():
        if path and Path(path).resolve() in given:
            raise ConfigError(f"{path}: {flag} names one of the command's inputs; give a file of its own")


def check_output_dir(path: str | None, flag: str) -> None:
    """Refuse, before any work, an output folder that is a file or lies under a file."""
    if not path:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{p}: {flag} names a folder to write into, and this is a file")
    _check_parents(p, flag)


def _check_parents(p: Path, flag: str) -> None:
    """The nearest existing folder above ``p`` must be a folder (``a/b/c`` under a file ``a`` cannot be made)."""
    for parent in p.parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise ConfigError(f"{parent}: {flag}'s folder is a file" if parent == p.parent else
                                  f"{parent}: is a file, so {flag} {p} cannot be made under it")
            return


def add_config_flags(ap: argparse.ArgumentParser, data: bool = True) -> None:
    """``--config``, ``--set`` (and ``--data``): every command builds its Config the same way."""
    ap.add_argument("--config", help="config file, or a shipped config by name: " + ", ".join(shipped_config_names())
                    + " (default: default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field (repeatable)")
    if data:
        ap.add_argument("--data", help="dataset root in the 7-Scenes layout (sets data.root; default: the synthetic default)")


def config_from_flags(args, shorthands: dict | None = None) -> Config:
    """The config file, then the flags that are shorthands for fields (``shorthands``, ``--data``), then ``--set``."""
    sets = [f"{k}={v}" for k, v in (shorthands or {}).items()]
    if getattr(args, "data", None):
        sets.append(f"data.root={Path(args.data).resolve()}")
    return apply_overrides(load_config(args.config), sets + list(args.set))


def info_scenes(info: dict) -> tuple:
    """The scenes a run was trained on, as its config records them (() = every scene under the root)."""
    return tuple(info.get("config", {}).get("data", {}).get("scenes", ()) or ())


def scenes_for(workdir: str, data: str | None = None, scenes: str | None = None):
    """(root, scenes, cfg) of the data a workdir was trained on (or of ``data``); ``scenes`` a comma list."""
    info, cfg = read_run(workdir)
    changes = {}
    if data:
        changes["root"] = str(Path(data).resolve())
    if scenes:
        changes["scenes"] = tuple(scenes.split(","))
    if changes:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **changes))
    root, loaded = load_scenes(cfg.data)
    trained = info.get("data", {})
    # The training fingerprint covers every scene it read: with --scene, compare the same set of scenes.
    fp = None
    if not data:
        full = loaded if not scenes else load_scenes(dataclasses.replace(cfg.data, scenes=info_scenes(info)), False)[1]
        fp = data_fingerprint(full)
    if data:
        print(f"data: {root} (given with --data)", file=sys.stderr)
    else:
        note = "" if fp is None or not trained.get("fingerprint") or fp == trained["fingerprint"] else \
            f"; WARNING: its frames or poses changed since training (fingerprint {trained['fingerprint']} -> {fp})"
        print(f"data: {root} (the data {workdir} was trained on{note})", file=sys.stderr)
    return root, loaded, cfg
