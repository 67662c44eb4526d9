"""Datasets: the 7-Scenes reader, the synthetic generator, pair lists and the input pipeline."""

from distillpose_jax.data.cameras import Intrinsics  # noqa: F401
from distillpose_jax.data.sevenscenes import (  # noqa: F401
    SCENES,
    DatasetError,
    Frame,
    Scene,
    list_scenes,
    load_color,
    load_dataset,
    load_depth,
    load_scene,
    read_pose,
    read_split,
)
