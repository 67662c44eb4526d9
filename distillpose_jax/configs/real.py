"""CPU-sized recipe for a real captured scene (a few hundred to a few thousand posed RGB-D frames).

Run: bin/reproduce --quick --data DIR            (--quick with --data picks this config)
     bin/train --config real --data DIR --stage pretrain
     bin/train --config real --data DIR --stage finetune --aux PA --homoscedastic

Found by measurement on the real RedKitchen development scene (600 database frames, 100 queries); the
ablation with every command, step count, time and median is in docs/results.md. What differs from the
synthetic default, and why:
* schedules in steps with a cosine decay: the held-out medians of a constant learning rate swing by a
  degree from one evaluation to the next, so the final weights were a lottery;
* more NN-Net pairs per frame: a small scene otherwise repeats the same pairs dozens of times;
* fine-tuning at the paper's learning rate (1e-4): at 1e-3 the head lost the pretrained rotation accuracy.
"""

import dataclasses

from distillpose_jax.config import DataConfig, OptimConfig, RunConfig
from distillpose_jax.configs.default import get_config as default_config
from distillpose_jax.data.mining import CamNetConfig, NNNetPairConfig


def get_config():
    cfg = default_config()
    return dataclasses.replace(
        cfg,
        data=DataConfig(image_size=32),
        nnnet=NNNetPairConfig(pairs_per_frame=8, min_overlap=0.45, stride=8),
        camnet=CamNetConfig(candidates=150, stride=8),
        pretrain=OptimConfig(optimizer="adam", lr=1e-3, batch_size=32, steps=1200, schedule="cosine", warmup_steps=50),
        finetune=OptimConfig(optimizer="sgd", lr=1e-4, momentum=0.9, batch_size=16, steps=400, schedule="cosine"),
        run=RunConfig(log_every=50, checkpoint_every=250),
    )
