"""DistillPose in JAX/Flax: lightweight camera localization with auxiliary learning.

    from distillpose_jax import localize, Database, load_model
"""

__version__ = "0.1.0"

_LAZY = {
    "localize": "distillpose_jax.inference",
    "localize_batch": "distillpose_jax.inference",
    "Localizer": "distillpose_jax.inference",
    "LocalizeOptions": "distillpose_jax.localize_options",
    "Database": "distillpose_jax.inference",
    "load_model": "distillpose_jax.inference",
    "build_database": "distillpose_jax.inference",
}


def __getattr__(name):  # lazy, so `import distillpose_jax.data` does not pull in the models
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'distillpose_jax' has no attribute {name!r}")


__all__ = list(_LAZY)
