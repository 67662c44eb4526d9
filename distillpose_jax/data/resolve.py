"""Which dataset a command works on: ``--data DIR`` or the cached synthetic default."""

from __future__ import annotations

from pathlib import Path

from distillpose_jax.data.sevenscenes import Scene, load_dataset


def resolve_data_root(data_cfg, override: str | None = None, verbose: bool = True) -> Path:
    root = override or data_cfg.root
    if root:
        return Path(root)
    from distillpose_jax.data.defaults import ensure_synthetic

    return ensure_synthetic(data_cfg.synthetic, verbose=verbose)


def load_scenes(data_cfg, override: str | None = None, verbose: bool = True) -> tuple[Path, dict[str, Scene]]:
    root = resolve_data_root(data_cfg, override, verbose)
    return root, load_dataset(root, data_cfg.scenes or None)
