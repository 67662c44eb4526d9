"""Which neighbours suit a trained head: the head applied to the neighbours other searches find.

    python tools/neighbour_probe.py --workdir out/fold-a-s0/finetune-PL+PA+H --data /tmp/folds/a

For every scene, the queries against its training frames: L1's nearest (the paper), L1's 10 nearest averaged
(the top-10 fusion row), the thumbnail's nearest and 10 nearest, unions of both, and searches on the stage-1
map pooled to a grid; the head always takes the 64-d descriptors. Prints the neighbour's and the head's
medians and the fractions within 10 cm / 10 deg and 25 cm / 10 deg (docs/results.md, "Better neighbours").
"""

from __future__ import annotations

import argparse
import os
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax import geometry  # noqa: E402
from distillpose_jax.cli.common import scenes_for  # noqa: E402
from distillpose_jax.data.images import network_images  # noqa: E402
from distillpose_jax.data.pipeline import ImageStore  # noqa: E402
from distillpose_jax.eval.evaluate import thumbnail  # noqa: E402
from distillpose_jax.inference import load_model, preprocess  # noqa: E402
from distillpose_jax.inference.search import nearest_neighbours  # noqa: E402
from distillpose_jax.models import max_pool_3x3_s2, normalize_images  # noqa: E402


def stage1_map(module, x):
    """The distilled encoder's stage-1 feature map (before the global average pool that makes L1): the first half
    of ``StageEncoder.__call__``. It stays a copy here: moving it into the model (``__call__`` pooling a maps
    method's output) changed a tiny study's tables, float differences that its short training amplifies."""
    enc = module.encoder
    x = nn.relu(enc.bn1(enc.conv1(normalize_images(x)), use_running_average=True))
    x = max_pool_3x3_s2(x)
    for b in range(3):
        x = enc.blocks[f"layer1_{b}"](x, False)
    return x


def grid(maps, g: int, per_cell: bool):
    b, h, w, c = maps.shape
    x = maps.reshape(b, g, h // g, g, w // g, c).mean((2, 4)).reshape(b, g * g, c)
    if per_cell:
        x = x / (np.linalg.norm(x, axis=-1, keepdims=True) + 1e-8)
    return x.reshape(b, -1)


def nearest(d_db, d_q, k):
    """(Q, k) database indices by ``inference.search``'s exact L2 k-NN."""
    desc = jnp.asarray(d_db, jnp.float32)
    return np.asarray(nearest_neighbours(jnp.asarray(d_q, jnp.float32), desc, jnp.sum(desc * desc, -1), k)[0])


def scene_maps(model, fmap, name, sc):
    """A scene's network images and stage-1 maps (``fmap``, a jitted ``stage1_map``): (im_db, im_q, m_db, m_q)."""
    store = ImageStore({name: sc}, model.image_size, progress=False)
    im_db, im_q = (network_images(f, model.image_size, store) for f in (sc.train, sc.test))
    m_db, m_q = (np.asarray(fmap(model.variables, preprocess(x, model.image_size))) for x in (im_db, im_q))
    return im_db, im_q, m_db, m_q


def scene_poses(sc):
    """(t_db, q_db, t_true, q_true): the training frames' poses, then the queries'."""
    return (np.stack([f.t for f in sc.train]), np.stack([f.q for f in sc.train]),
            np.stack([f.t for f in sc.test]), np.stack([f.q for f in sc.test]))


def medians(t, q, t_true, q_true) -> dict:
    """Median errors (m, deg) and the fractions within 10 cm / 10 deg and 25 cm / 10 deg."""
    e_t = np.asarray(geometry.translation_error(t, t_true))
    e_r = np.asarray(geometry.rotation_error_deg(q, q_true))
    return {"t": float(np.median(e_t)), "r": float(np.median(e_r)),
            "f10": float(np.mean((e_t <= .1) & (e_r <= 10))), "f25": float(np.mean((e_t <= .25) & (e_r <= 10)))}


def cell(t, q, t_true, q_true) -> str:
    """``medians`` as a table cell."""
    m = medians(t, q, t_true, q_true)
    return f"{m['t']:.3f} m, {m['r']:.2f} deg, {100 * m['f10']:.0f} / {100 * m['f25']:.0f} %"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="a fine-tuned (distilled) workdir")
    ap.add_argument("--data", help="its dataset (default: the one it was trained on)")
    args = ap.parse_args(argv)
    model = load_model(args.workdir)
    _, scenes, _ = scenes_for(args.workdir, args.data)
    fmap = jax.jit(lambda v, x: model.model.apply(v, x, method=stage1_map))
    for name, sc in scenes.items():
        im_db, im_q, m_db, m_q = scene_maps(model, fmap, name, sc)
        f_db, f_q = m_db.mean((1, 2)), m_q.mean((1, 2))
        t_db, q_db, t_true, q_true = scene_poses(sc)

        def composed(idx):  # (Q, k) neighbour indices -> the head's poses (Q, k, 3), (Q, k, 4)
            q_n, k = idx.shape
            t_rel, q_rel = model.relative(jnp.asarray(f_db[idx.reshape(-1)]), jnp.asarray(np.repeat(f_q, k, 0)))
            t, q = geometry.compose_pose(t_db[idx.reshape(-1)], q_db[idx.reshape(-1)], t_rel, q_rel, frame=model.frame)
            return np.asarray(t).reshape(q_n, k, 3), np.asarray(q).reshape(q_n, k, 4)

        def row(label, idx):
            t, q = composed(idx)
            mean_t, mean_q = geometry.mean_pose(t, q)
            truth = (t_true, q_true)
            print(f"{name} | {label} | neighbour {cell(t_db[idx[:, 0]], q_db[idx[:, 0]], *truth)} | head "
                  f"{cell(t[:, 0], q[:, 0], *truth)} | head, averaged over {idx.shape[1]} "
                  f"{cell(np.asarray(mean_t), np.asarray(mean_q), *truth)}")

        th_db, th_q = thumbnail(im_db), thumbnail(im_q)
        l1, th = nearest(f_db, f_q, 10), np.argsort(-(th_q @ th_db.T), 1, kind="stable")[:, :10]
        row("L1 nearest 10", l1)
        row("thumbnail nearest 10", th)
        row("L1 3 + thumbnail 3", np.concatenate([l1[:, :3], th[:, :3]], 1))
        row("L1 10 + thumbnail 10", np.concatenate([l1, th], 1))
        for g, per_cell in ((2, False), (4, True), (8, False)):
            row(f"stage-1 map {g}x{g}{' per cell' if per_cell else ''}", nearest(grid(m_db, g, per_cell), grid(m_q, g, per_cell), 10))


if __name__ == "__main__":
    main()
