"""Inference: trained models, databases, nearest-neighbour search, ``localize``, NN-Net's baseline, ONNX."""

from distillpose_jax.inference.database import Database, Pose, build_database  # noqa: F401
from distillpose_jax.inference.localize import (  # noqa: F401
    Localizer,
    localize,
    localize_batch,
    localize_ensemble,
)
from distillpose_jax.inference.model import (  # noqa: F401
    LoadedModel,
    LocalizeError,
    load_model,
    preprocess,
)
