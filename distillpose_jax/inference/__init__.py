"""Inference: trained models, databases, nearest-neighbour search, ``localize``, NN-Net's baseline.

The geometric path these use for ``refine='pnp'`` and for databases without a model is ``distillpose_jax.pnp``,
which imports without JAX (the ONNX Runtime script ``deploy/onnx_localize.py`` runs it where JAX is absent).
"""

from distillpose_jax.infra.errors import LocalizeError  # noqa: F401
from distillpose_jax.inference.database import Database, Pose, build_database  # noqa: F401
from distillpose_jax.inference.localize import (  # noqa: F401
    Localizer,
    localize,
    localize_batch,
    localize_ensemble,
)
from distillpose_jax.inference.model import (  # noqa: F401
    LoadedModel,
    load_model,
    preprocess,
)
