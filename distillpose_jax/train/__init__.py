"""Training: pure steps (``steps``), the loop (``trainer``) and the paper's stages (``stages``)."""

from distillpose_jax.train.stages import (  # noqa: F401
    TrainingLists,
    distill,
    mine_training_lists,
    run_finetune,
    run_pretrain,
    select_pretrain,
    validation_score,
)
from distillpose_jax.train.trainer import TrainingDivergedError  # noqa: F401
