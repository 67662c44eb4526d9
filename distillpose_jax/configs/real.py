"""CPU-sized recipe for a real captured scene (a few hundred to a few thousand posed RGB-D frames).

Run: bin/reproduce --quick --data DIR            (--quick with --data picks this config)
     bin/reproduce --quick --data DIR --set run.pretrain_seeds=3 --set run.ensemble=true
                                                  (adds the 3-seed ensemble variant's rows; 3x the training)
     bin/train --config real --data DIR --stage pretrain
     bin/train --config real --data DIR --stage finetune --aux PA --homoscedastic

Found by measurement on the real RedKitchen development scene (600 database frames, 100 queries); the
ablation with its commands, step counts, times and medians is in docs/results.md. What differs from the
synthetic default, and why:
* a cosine decay: with a constant learning rate the held-out medians swing by a degree or more from one
  validation to the next, so the final weights depend on where the schedule happens to stop;
* more NN-Net pairs per frame (8): a small scene otherwise repeats the same pairs dozens of times;
* fine-tuning at the paper's learning rate (1e-4): at the default's 1e-3 the head lost most of its gain.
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
