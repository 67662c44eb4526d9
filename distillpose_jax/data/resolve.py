"""Which dataset a command works on: ``--data DIR`` or the cached synthetic default."""

from __future__ import annotations

from pathlib import Path

from distillpose_jax.data.defaults import ensure_synthetic
from distillpose_jax.data.sevenscenes import Scene, load_dataset


def resolve_data_root(data_cfg, verbose: bool = True) -> Path:
    """``data.root``, or the synthetic default (generated once into the cache) when it is empty."""
    if data_cfg.root:
        return Path(data_cfg.root)
    return ensure_synthetic(data_cfg.synthetic, verbose=verbose)


def load_scenes(data_cfg, verbose: bool = True) -> tuple[Path, dict[str, Scene]]:
    root = resolve_data_root(data_cfg, verbose)
    return root, load_dataset(root, data_cfg.scenes or None)
