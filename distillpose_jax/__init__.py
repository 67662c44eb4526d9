"""DistillPose in JAX/Flax: lightweight camera localization with auxiliary learning."""

__version__ = "0.1.0"
