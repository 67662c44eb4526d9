"""Tiny variant for tests: a few dozen 80x60 frames, 32x32 inputs, a handful of steps.

Run: bin/train --config configs/tiny.py --stage pretrain --workdir /tmp/tiny
"""

import dataclasses

from distillpose_jax.config import DataConfig, ModelConfig, OptimConfig, RunConfig
from distillpose_jax.configs.default import get_config as default_config
from distillpose_jax.data.camnet import CamNetConfig
from distillpose_jax.data.mining import NNNetPairConfig
from distillpose_jax.data.synthetic import SyntheticConfig


def get_config():
    cfg = default_config()
    return dataclasses.replace(
        cfg,
        # one residual block per stage (ResNet34 has 3/4/6/3): the tests check the pipeline's plumbing, and the
        # paper's encoder takes several times longer to compile and train (docs/history.md, "Test suite (history)")
        model=ModelConfig(stage_blocks=(1, 1, 1, 1)),
        data=DataConfig(image_size=32, synthetic=SyntheticConfig(num_scenes=2, sequences_per_scene=3, n_train=2,
                                                                  frames_per_sequence=12, width=80, height=60, seed=1)),
        nnnet=NNNetPairConfig(pairs_per_frame=2, candidates=23, min_overlap=0.1, stride=4),
        camnet=CamNetConfig(candidates=23, easy_min_overlap=0.3, medium_min_overlap=0.15, medium_min_rotation_deg=15.0,
                            hard_min_overlap=0.01, hard_max_overlap=0.3, stride=4),
        pretrain=OptimConfig(optimizer="adam", lr=1e-3, batch_size=4, steps=24),
        finetune=OptimConfig(optimizer="sgd", lr=1e-3, batch_size=4, steps=8),
        # one checkpoint, at the end (step 24): each holds the encoder and its Adam moments (36 MB; 150 MB with
        # ResNet34's blocks), so saving often dominated a tiny pretraining; tests that need another cadence set
        # run.checkpoint_every
        run=RunConfig(log_every=2, checkpoint_every=24, keep_checkpoints=2, eval_pairs=8),
    )
