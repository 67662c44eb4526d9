"""Which dataset a command works on: ``--data DIR`` or the cached synthetic default."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from distillpose_jax.data.defaults import ensure_synthetic
from distillpose_jax.data.sevenscenes import Scene, list_scenes, load_dataset
from distillpose_jax.infra.errors import DatasetError


def resolve_data_root(data_cfg, verbose: bool = True) -> Path:
    """``data.root``, or the synthetic default (generated once into the cache) when it is empty."""
    if data_cfg.root:
        return Path(data_cfg.root)
    return ensure_synthetic(data_cfg.synthetic, verbose=verbose)


def load_scenes(data_cfg, verbose: bool = True) -> tuple[Path, dict[str, Scene]]:
    root = resolve_data_root(data_cfg, verbose)
    return root, load_dataset(root, data_cfg.scenes or None)


def load_scenes_from(root: str | Path, scene: str) -> tuple[Path, dict[str, Scene]]:
    """(root, {scene: Scene}) of one scene of a dataset folder a user names (``--data``), without a config; a
    scene not there is refused naming the ones that are."""
    root = Path(root)
    names = list_scenes(root)
    if scene not in names:
        raise DatasetError(f"{root}: has no scene {scene!r} (its scenes: {', '.join(names)})")
    return root, load_dataset(root, [scene])


EXTRA_PREFIX = "extra"


def load_extra_scenes(data_cfg, target: dict[str, Scene]) -> dict[str, Scene]:
    """The scenes of ``data.extra_roots`` as training sees them: named ``extraK-NAME`` (K the root's place in the
    list), their training frames only (``test`` empty: nothing of theirs validates or is evaluated)."""
    out: dict[str, Scene] = {}
    for k, root in enumerate(data_cfg.extra_roots):
        if not Path(root).is_dir():
            raise DatasetError(f"{root}: data.extra_roots names a dataset folder, and this is not one")
        for name, sc in load_dataset(Path(root)).items():
            key = f"{EXTRA_PREFIX}{k}-{name}"
            if key in target:
                raise DatasetError(f"{root}: its scene {name!r} would be named {key!r}, as a scene of data.root is")
            out[key] = dataclasses.replace(sc, name=key, train=[dataclasses.replace(f, scene=key) for f in sc.train], test=[])
    return out


def holdout_view(scenes: dict[str, Scene], fraction: float) -> dict[str, Scene]:
    """The scenes as training sees them with ``data.holdout_fraction``: ``train`` keeps all but the last
    ``ceil(fraction * n)`` frames of every training sequence, ``test`` is those held-out frames (the validation
    queries). The real test frames are not in the view at all. ``fraction == 0`` returns ``scenes`` unchanged
    (validation then uses the test split, which is fine for watching a run but not for choosing between runs).
    """
    if fraction <= 0:
        return scenes
    out = {}
    for name, sc in scenes.items():
        keep, held = [], []
        for seq in dict.fromkeys(f.sequence for f in sc.train):
            frames = sorted((f for f in sc.train if f.sequence == seq), key=lambda f: f.index)
            n_held = min(math.ceil(fraction * len(frames)), len(frames) - 1)
            keep += frames[: len(frames) - n_held]
            held += frames[len(frames) - n_held :]
        out[name] = dataclasses.replace(sc, train=keep, test=held)
    return out
