"""Inference: trained models, databases, nearest-neighbour search, ``localize``, NN-Net's baseline, ONNX.

Where JAX is not installed (a deployment with ONNX Runtime) only the modules that do not need it import:
``inference.geometric`` and its features, vocabulary and triangulation (OpenCV and numpy), which
``inference.onnx_localize`` uses for its PnP refinement.
"""

from distillpose_jax.errors import LocalizeError  # noqa: F401

try:
    import jax  # noqa: F401
except ModuleNotFoundError as e:  # the numpy / ONNX Runtime path: the names below are not available
    if e.name != "jax":
        raise
else:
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
