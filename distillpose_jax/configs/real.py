"""CPU-sized recipe for a real captured scene (a few hundred to a few thousand posed RGB-D frames).

Run: bin/reproduce --quick --data DIR            (--quick with --data picks this config)
     bin/reproduce --quick --data DIR --set run.pretrain_seeds=3 --set run.ensemble=true
                                                  (adds the 3-seed ensemble variant's rows; 3x the training)
     bin/train --config real --data DIR --stage pretrain
     bin/train --config real --data DIR --stage finetune --aux PA --homoscedastic

Chosen on fold a of the real RedKitchen development scene and reported on folds b, c and d (docs/results.md,
"Unseen frames"; the ablation with its commands: docs/history.md). Every field that differs from the synthetic default (``configs/default.py``), and why:
* ``nnnet.pairs_per_frame = 8`` (default 2): a small scene otherwise repeats the same pairs dozens of times;
* ``nnnet.stride = 8``, ``camnet.stride = 8`` (default 4): 640x480 frames, so the same sampling density as
  the default's stride 4 at 160x120;
* ``camnet.medium_min_rotation_deg = 60`` (default 40; CamNet's own value): handheld footage is adapted down
  by ``camnet.adapt`` where it lacks such pairs;
* ``pretrain.steps = 1200``, ``pretrain.schedule = "cosine"``, ``pretrain.warmup_steps = 50`` and
  ``finetune.schedule = "cosine"``: with a constant learning rate the held-out medians swing by a degree or
  more from one validation to the next, so the final weights depend on where the schedule happens to stop;
* ``finetune.lr = 1e-4`` (default 1e-3; the paper's): at 1e-3 the head lost most of its gain.
Everything else is the default's, including the extra rows' settings ``localize.head_step = 0.5``,
``localize.gate = 0.05``, ``localize.top_k = 10`` and ``localize.refine = "pnp"``, all chosen on fold a.
"""

import dataclasses

from distillpose_jax.configs.default import get_config as default_config


def get_config():
    cfg = default_config()
    return dataclasses.replace(
        cfg,
        nnnet=dataclasses.replace(cfg.nnnet, pairs_per_frame=8, stride=8),
        camnet=dataclasses.replace(cfg.camnet, medium_min_rotation_deg=60.0, stride=8),
        pretrain=dataclasses.replace(cfg.pretrain, steps=1200, schedule="cosine", warmup_steps=50),
        finetune=dataclasses.replace(cfg.finetune, lr=1e-4, schedule="cosine"),
    )
