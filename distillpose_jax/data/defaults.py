"""The embedded default dataset: synthetic scenes generated once into a cache folder.

The cache folder is ``$DISTILLPOSE_CACHE`` or ``~/.cache/distillpose_jax``; each
configuration gets its own sub-folder keyed by a hash of its settings. A folder is
used only once its ``COMPLETE`` marker exists, so an interrupted generation is
redone rather than silently read half-written.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

from distillpose_jax.infra import atomic
from distillpose_jax.data.synthetic import SyntheticConfig, generate_dataset

COMPLETE_MARKER = "COMPLETE"


def cache_root() -> Path:
    return Path(os.environ.get("DISTILLPOSE_CACHE", Path.home() / ".cache" / "distillpose_jax"))


def synthetic_key(cfg: SyntheticConfig) -> str:
    blob = json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()
    return "synthetic-" + hashlib.sha1(blob).hexdigest()[:10]


def ensure_synthetic(cfg: SyntheticConfig = SyntheticConfig(), verbose: bool = True) -> Path:
    """Path of the synthetic dataset for ``cfg``, generating it on first use.

    Several processes may ask at once (the hosts of a multi-host run, parallel test workers): each generates
    into its own ``.partial-HOST-PID`` folder and the first to finish renames it into place; the others find
    the finished folder and drop their copy (the generation is deterministic, so the copies are equal).
    """
    out = cache_root() / synthetic_key(cfg)
    if (out / COMPLETE_MARKER).is_file():
        if verbose:
            print(f"synthetic scenes: {out} (cached; $DISTILLPOSE_CACHE sets the folder)", file=sys.stderr)
        return out
    if out.exists() and not (out / COMPLETE_MARKER).is_file():  # no marker: not a finished generation
        shutil.rmtree(out, ignore_errors=True)
    atomic.remove_dead_partials(out)
    tmp = atomic.partial_dir(out)
    shutil.rmtree(tmp, ignore_errors=True)
    if verbose:
        print(f"generating the synthetic default dataset into {out} (once; $DISTILLPOSE_CACHE sets the folder)")
    try:
        generate_dataset(tmp, cfg, verbose=verbose)
        atomic.write_text(tmp / COMPLETE_MARKER, "ok\n")
        try:
            tmp.rename(out)
        except OSError:
            if not (out / COMPLETE_MARKER).is_file():  # not another process's finished copy: a real failure
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
