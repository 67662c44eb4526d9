"""CPU-sized default on the synthetic scenes (what runs when no --config is given; `bin/reproduce --quick`).

Run: bin/train --stage pretrain
     bin/train --stage finetune --aux PA --homoscedastic

Sized so that `bin/reproduce --quick` (pretraining, eleven fine-tuned variants, seventeen evaluated rows)
takes about 20 minutes on 2 CPU cores: 32x32 inputs (4x cheaper per step than 64x64, and measured to learn
as fast per step), 980 pretraining steps (2 passes over ~15,700 NN-Net pairs), 400 fine-tuning steps per variant.
Schedules count optimizer steps, so a small scene trains as long as a large one.
"""

import dataclasses

from distillpose_jax.config import Config, DataConfig, OptimConfig, RunConfig
from distillpose_jax.data.camnet import CamNetConfig
from distillpose_jax.data.mining import NNNetPairConfig


def get_config() -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        data=DataConfig(image_size=32),
        # Both overlaps >= 0.45 (NN-Net's "sufficiently overlapping"): closer pairs, closer to what retrieval
        # returns at test time; measured better than 0.2 for the final pose. Stride 4 at 160x120 frames.
        nnnet=NNNetPairConfig(pairs_per_frame=2, min_overlap=0.45, stride=4),
        # The synthetic trajectories give few pairs that overlap by > 30 % and are rotated by
        # > 60 degrees (CamNet 'medium'); 40 degrees keeps most anchors. configs/paper.py keeps 60.
        camnet=CamNetConfig(candidates=150, medium_min_rotation_deg=40.0, stride=4),
        pretrain=OptimConfig(optimizer="adam", lr=1e-3, batch_size=32, steps=980),
        finetune=OptimConfig(optimizer="sgd", lr=1e-3, momentum=0.9, batch_size=16, steps=400),
        run=RunConfig(log_every=50, checkpoint_every=250),
    )
