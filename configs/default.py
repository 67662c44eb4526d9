"""CPU-sized default on the synthetic scenes (what runs when no --config is given).

Run: bin/train --stage pretrain
     bin/train --stage finetune --aux PA --homoscedastic
"""

import dataclasses

from distillpose_jax.config import Config, DataConfig, OptimConfig, RunConfig
from distillpose_jax.data.mining import CamNetConfig, NNNetPairConfig


def get_config() -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        data=DataConfig(image_size=64),
        nnnet=NNNetPairConfig(pairs_per_frame=2),
        # The synthetic trajectories give few pairs that overlap by > 30 % and are rotated by
        # > 60 degrees (CamNet 'medium'); 40 degrees keeps most anchors. configs/paper.py keeps 60.
        camnet=CamNetConfig(candidates=150, medium_min_rotation_deg=40.0),
        pretrain=OptimConfig(optimizer="adam", lr=3e-4, batch_size=32, epochs=3),
        finetune=OptimConfig(optimizer="sgd", lr=1e-3, momentum=0.9, batch_size=16, epochs=2),
        run=RunConfig(log_every=20, checkpoint_every=200),
    )
