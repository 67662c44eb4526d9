"""Inference: trained models, databases, nearest-neighbour search, ``localize``, NN-Net's baseline, ONNX."""

from distillpose_jax.inference.database import Database, Pose, build_database  # noqa: F401
from distillpose_jax.inference.localize import localize, localize_batch, localize_ensemble  # noqa: F401
from distillpose_jax.inference.model import LoadedModel, LocalizeError, load_model, preprocess  # noqa: F401
