"""The paper's setup on the real 7-Scenes (a GPU job).

Run: bin/train --config configs/paper.py --data /path/to/7scenes --stage pretrain --init imagenet=resnet34.npz
     bin/train --config configs/paper.py --data /path/to/7scenes --stage finetune --aux PA --homoscedastic

Pretraining: NN-Net pairs, Adam, lr 1e-4, batch 128, 300 epochs, 224x224.
Fine-tuning: CamNet quadruplets, SGD (momentum 0.9, not given in the paper), lr 1e-4, batch 128, 75 epochs.
In steps (schedules count steps here): 7-Scenes has 26,000 training frames; 4 NN-Net pairs per frame at batch
128 are 815 steps per pass, so 300 epochs = 244,000 steps; one quadruplet per frame at batch 128 is 203 steps
per pass, so 75 epochs = 15,200 steps.

On N hosts (one process per host, every host sees the same data root and workdir on a shared file system;
batch 128 must be a multiple of the total device count):
     JAX_COORDINATOR_ADDRESS=host0:12345 JAX_NUM_PROCESSES=N JAX_PROCESS_ID=i \
       bin/train --config configs/paper.py --data /shared/7scenes --workdir /shared/runs/pretrain --stage pretrain
on host i = 0 .. N-1 (under SLURM, `srun bin/train ...` sets all three). Each host feeds its 128/N rows of every
batch; process 0 writes run.json, metrics and TensorBoard; README "Several machines".
"""

import dataclasses

from distillpose_jax.config import Config, DataConfig, OptimConfig, RunConfig


def get_config() -> Config:
    cfg = Config()
    return dataclasses.replace(
        cfg,
        data=DataConfig(image_size=224),
        pretrain=OptimConfig(optimizer="adam", lr=1e-4, batch_size=128, steps=244_000),
        finetune=OptimConfig(optimizer="sgd", lr=1e-4, momentum=0.9, batch_size=128, steps=15_200),
        run=RunConfig(log_every=100, checkpoint_every=2000),
    )
