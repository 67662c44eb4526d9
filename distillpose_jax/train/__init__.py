"""Training: pure steps (``steps``), the loop (``trainer``) and the paper's stages (``stages``)."""

from distillpose_jax.train.stages import distill, run_finetune, run_pretrain, select_pretrain, validation_score  # noqa: F401
from distillpose_jax.train.trainer import TrainingDivergedError  # noqa: F401
