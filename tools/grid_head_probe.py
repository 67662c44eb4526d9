"""Does a pose head that sees spatial layout correct rotation better? A probe on a trained model's frozen encoder.

    python tools/grid_head_probe.py --finetune out/fold-a-s0/finetune-PL+PA+H --pretrain out/fold-a-s0/pretrain \
        --data /tmp/folds/a [--grid 2] [--steps 3000] [--seed 0]

The 64-d L1 descriptor is the stage-1 map averaged over the whole image, nearly blind to the shifts a small
rotation makes, and on unseen folds the head's rotation is what fails (docs/results.md, "A ceiling for
neighbours"). This trains a new head, Dense(256) -> ReLU -> Dense(7) as P1 but on the stage-1 map pooled to a
``grid`` x ``grid`` layout of cells (grid^2 x 64 numbers an image), on the pretraining's own NN-Net pairs, with
the encoder frozen (the fine-tuned workdir's), L_PL with beta 1 (Adam, lr 1e-3, batch 256). It is then applied to
the same neighbours the paper's row uses (L1's nearest database frame): rows for the shipped head, the grid head,
and the grid head's rotation with the shipped head's translation. Nothing here is part of the package.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax import geometry  # noqa: E402
from distillpose_jax.cli.common import scenes_for  # noqa: E402
from distillpose_jax.data.pairs import read_nnnet_pairs  # noqa: E402
from distillpose_jax.inference import load_model  # noqa: E402
from tools.head_refit_probe import parse_setting, train_head  # noqa: E402
from tools.neighbour_probe import cell, grid, nearest, scene_maps, scene_poses, stage1_map  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--finetune", required=True, help="a fine-tuned L1 workdir (its encoder is frozen)")
    ap.add_argument("--pretrain", required=True, help="its pretraining workdir (for nnnet_pairs.txt)")
    ap.add_argument("--data", help="its dataset (default: the one it was trained on)")
    ap.add_argument("--grid", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    model = load_model(args.finetune)
    _, scenes, _ = scenes_for(args.finetune, args.data)
    pairs = read_nnnet_pairs(Path(args.pretrain) / "nnnet_pairs.txt")
    fmap = jax.jit(lambda v, x: model.model.apply(v, x, method=stage1_map))
    for name, sc in scenes.items():
        _, _, m_db, m_q = scene_maps(model, fmap, name, sc)
        f_db, f_q = m_db.mean((1, 2)), m_q.mean((1, 2))
        g_db, g_q = grid(m_db, args.grid, False), grid(m_q, args.grid, False)
        row = {f.name: i for i, f in enumerate(sc.train)}
        keep = [i for i, s in enumerate(pairs.scenes) if s == name and pairs.db[i] in row and pairs.query[i] in row]
        a = np.array([row[pairs.db[i]] for i in keep])
        b = np.array([row[pairs.query[i]] for i in keep])
        print(f"{name}: {len(keep)} training pairs, grid {args.grid}x{args.grid} ({g_db.shape[1]} numbers an image)",
              file=sys.stderr)
        # the refit probe's plain head ('base': no regulariser), 256 wide, on the grid cells
        grid_head, _ = train_head(g_db, a, b, pairs.t[keep], pairs.q[keep], parse_setting("base"), 0.0, args.steps,
                                  args.seed, hidden=256)

        t_db, q_db, t_true, q_true = scene_poses(sc)
        nn = nearest(f_db, f_q, 1)[:, 0]
        t_rel, q_rel = model.relative(jnp.asarray(f_db[nn]), jnp.asarray(f_q))
        t_p, q_p = geometry.compose_pose(t_db[nn], q_db[nn], t_rel, q_rel, frame=model.frame)
        gt_rel, gq_rel, _ = grid_head(g_db[nn], g_q)
        t_g, q_g = geometry.compose_pose(t_db[nn], q_db[nn], gt_rel, gq_rel, frame=model.frame)
        print(f"| {name} | neighbour | {cell(t_db[nn], q_db[nn], t_true, q_true)} |")
        print(f"| {name} | shipped head | {cell(t_p, q_p, t_true, q_true)} |")
        print(f"| {name} | grid head | {cell(t_g, q_g, t_true, q_true)} |")
        print(f"| {name} | shipped translation, grid rotation | {cell(t_p, q_g, t_true, q_true)} |")
        # and on the training frames themselves (leave-self-out nearest): how much the grid head memorises
        d = ((f_db[:, None] - f_db[None]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        nn_tr = np.argmin(d, 1)
        gt_tr, gq_tr, _ = grid_head(g_db[nn_tr], g_db)
        t_tr, q_tr = geometry.compose_pose(t_db[nn_tr], q_db[nn_tr], gt_tr, gq_tr, frame=model.frame)
        print(f"| {name} | grid head, training frames as queries (own neighbour left out) | {cell(t_tr, q_tr, t_db, q_db)} |")


if __name__ == "__main__":
    main()
