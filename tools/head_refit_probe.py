"""Does a regularised pose head generalise better? A new head refit on a trained model's frozen descriptors.

    python tools/head_refit_probe.py --finetune out/fold-a-s0/finetune-PL+PA+H --pretrain out/fold-a-s0/pretrain \
        --data /tmp/folds/a [--settings base,noise=1,retr] [--seeds 0,1,2] [--steps 3000] [--json OUT]

On unseen folds the shipped L1 head memorises its training frames (docs/results.md, "it memorises"). This trains a
new head shaped as P1 (Dense 128 -> ReLU -> Dense 7 on [f_db, f_q]) on the fine-tuned encoder's frozen 64-d
descriptors, L_PL with beta 1, Adam lr 1e-3, batch 256, 3,000 steps, each pair in a random order (a swapped
pair's label is its exact inverse, as in pretraining), under one setting:

* ``base``: the pretraining's NN-Net pairs, no regulariser (does the refit reproduce the shipped head?);
* ``noise=S``: Gaussian noise on both descriptors, std S x d / sqrt(64), d the median distance from a training
  frame to its nearest database frame outside +-30 frames of its own sequence: queries the encoder has not seen
  lie farther from the database than training frames do (inference/confidence.py);
* ``drop=P``: input dropout P;
* ``wd=W``: AdamW's decoupled weight decay W;
* ``retr``: the pairs retrieval will give it: each training frame with its 5 nearest database frames by
  descriptor outside +-30 frames of its own sequence; ``mined+retr``: both pair sets;
* ``logvar``: per-sample log-variance (Kendall and Gal's aleatoric weighting, Laplace form): the head outputs
  7 + 2 numbers (s_t, s_q) and the loss is |t - t_hat|_1 e^(-s_t) + s_t + |q - q_hat|_1 e^(-s_q) + s_q; its s_t
  on the query's pair is compared, as a confidence, with the descriptor distance (Spearman against the error).

It is then applied as the paper's row applies P1 (the query's nearest database frame) and as the top-10 fusion
row does (the mean of the 10 nearest's composed poses). One JSON line per (setting, seed) on stdout; nothing here
is part of the package.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.stats

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax import geometry  # noqa: E402
from distillpose_jax.cli.common import scenes_for  # noqa: E402
from distillpose_jax.data.images import network_images  # noqa: E402
from distillpose_jax.data.pairs import pair_labels, read_nnnet_pairs  # noqa: E402
from distillpose_jax.data.pipeline import ImageStore  # noqa: E402
from distillpose_jax.inference import load_model, preprocess  # noqa: E402
from distillpose_jax.losses import pose_loss  # noqa: E402
from distillpose_jax.models import MLPHead, split_pose  # noqa: E402
from tools.neighbour_probe import medians, nearest, scene_poses  # noqa: E402

WINDOW = 30  # frames either side of a training frame, in its own sequence, that it may not be paired with


def parse_setting(s: str) -> dict:
    out = {"name": s, "pairs": "mined", "noise": 0.0, "drop": 0.0, "wd": 0.0, "logvar": False}
    for part in s.split(","):
        key, _, value = part.partition("=")
        if key == "base":
            continue
        if key == "logvar":
            out["logvar"] = True
        elif key in ("retr", "mined+retr"):
            out["pairs"] = key
        elif key in ("noise", "drop", "wd"):
            out[key] = float(value)
        else:
            raise SystemExit(f"unknown setting {part!r}")
    return out


def outside_window(frames) -> np.ndarray:
    """(N, N) True where frame j may be paired with frame i: another sequence, or more than WINDOW frames away."""
    seq = np.array([f.sequence for f in frames])
    idx = np.array([f.index for f in frames])
    return (seq[:, None] != seq[None]) | (np.abs(idx[:, None] - idx[None]) > WINDOW)


def train_head(f, a, b, t, q, setting: dict, scale: float, steps: int, seed: int, hidden: int, batch: int = 256):
    """A new head (Dense ``hidden`` -> ReLU -> Dense 7, or 9 with ``logvar``) trained on feature rows ``f[a]``
    (database side) and ``f[b]`` (query side) with labels ``t``, ``q``: Adam lr 1e-3 (AdamW with ``wd``),
    ``steps`` batches of ``batch`` pairs, each in a random order (a swapped pair's label is its exact inverse, as in
    pretraining). Returns (apply: (f_db, f_q) -> (t_rel, q_rel, s_t or None), the last batch's loss)."""
    head = MLPHead(hidden, 9 if setting["logvar"] else 7)
    key = jax.random.key(seed)
    params = head.init(key, f[:1], f[:1])
    tx = optax.adamw(1e-3, weight_decay=setting["wd"]) if setting["wd"] else optax.adam(1e-3)
    opt = tx.init(params)
    f, t, q = (jnp.asarray(x, jnp.float32) for x in (f, t, q))
    a, b = jnp.asarray(a), jnp.asarray(b)
    sigma, p = setting["noise"] * scale, setting["drop"]

    @jax.jit
    def step(params, opt, idx, swap, key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        fa, fb = f[a[idx]], f[b[idx]]
        fa, fb = jnp.where(swap[:, None], fb, fa), jnp.where(swap[:, None], fa, fb)
        fa = fa + sigma * jax.random.normal(k1, fa.shape)
        fb = fb + sigma * jax.random.normal(k2, fb.shape)
        if p:
            fa = fa * jax.random.bernoulli(k3, 1 - p, fa.shape) / (1 - p)
            fb = fb * jax.random.bernoulli(k4, 1 - p, fb.shape) / (1 - p)
        tt = jnp.where(swap[:, None], -t[idx], t[idx])
        qq = jnp.where(swap[:, None], geometry.quat_conj(q[idx]), q[idx])

        def loss_fn(pr):
            raw = head.apply(pr, fa, fb)
            t_hat, q_hat = split_pose(raw[..., :7])
            if not setting["logvar"]:
                return pose_loss(t_hat, q_hat, tt, qq)
            s_t, s_q = raw[..., 7], raw[..., 8]
            l_t = jnp.sum(jnp.abs(t_hat - tt), -1)
            l_q = jnp.sum(jnp.abs(q_hat - qq), -1)
            return jnp.mean(l_t * jnp.exp(-s_t) + s_t + l_q * jnp.exp(-s_q) + s_q)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        upd, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, upd), opt, loss

    rng = np.random.default_rng(seed)
    for i in range(steps):
        key, sub = jax.random.split(key)
        idx = rng.integers(0, len(t), batch)
        params, opt, loss = step(params, opt, jnp.asarray(idx), jnp.asarray(rng.random(batch) < 0.5), sub)
    def apply(x, y):  # -> t_rel, q_rel, s_t (None without logvar)
        raw = head.apply(params, jnp.asarray(x), jnp.asarray(y))
        return (*split_pose(raw[..., :7]), np.asarray(raw[:, 7]) if setting["logvar"] else None)

    return apply, float(loss)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--finetune", required=True, help="a fine-tuned L1 workdir (its encoder is frozen)")
    ap.add_argument("--pretrain", required=True, help="its pretraining workdir (for nnnet_pairs.txt)")
    ap.add_argument("--data", help="its dataset (default: the one it was trained on)")
    ap.add_argument("--settings", default="base")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args(argv)
    model = load_model(args.finetune)
    _, scenes, _ = scenes_for(args.finetune, args.data)
    pairs = read_nnnet_pairs(Path(args.pretrain) / "nnnet_pairs.txt")
    settings = [parse_setting(s) for s in args.settings.split(";")]
    for name, sc in scenes.items():
        store = ImageStore({name: sc}, model.image_size, progress=False)
        f_db, f_q = (np.asarray(model.embed(preprocess(network_images(fr, model.image_size, store), model.image_size)))
                     for fr in (sc.train, sc.test))
        t_db, q_db, t_true, q_true = scene_poses(sc)
        allowed = outside_window(sc.train)
        d2 = np.where(allowed, ((f_db[:, None] - f_db[None]) ** 2).sum(-1), np.inf)
        scale = float(np.median(np.sqrt(d2.min(1)))) / np.sqrt(f_db.shape[1])
        row = {f.name: i for i, f in enumerate(sc.train)}
        keep = [i for i, s in enumerate(pairs.scenes) if s == name and pairs.db[i] in row and pairs.query[i] in row]
        mined = (np.array([row[pairs.db[i]] for i in keep]), np.array([row[pairs.query[i]] for i in keep]),
                 pairs.t[keep], pairs.q[keep])
        order = np.argsort(d2, 1, kind="stable")[:, :5]
        rb, ra = np.repeat(np.arange(len(f_db)), 5), order.reshape(-1)
        rt, rq = pair_labels([sc.train[i] for i in ra], [sc.train[i] for i in rb], model.frame)
        retr = (ra, rb, rt, rq)
        nn10 = nearest(f_db, f_q, 10)
        base_t, base_q = geometry.compose_pose(t_db[nn10[:, 0]], q_db[nn10[:, 0]],
                                               *model.relative(jnp.asarray(f_db[nn10[:, 0]]), jnp.asarray(f_q)),
                                               frame=model.frame)
        common = {"scene": name, "finetune": args.finetune, "pairs_mined": len(keep), "pairs_retr": len(ra),
                  "noise_unit": scale,
                  "neighbour": medians(t_db[nn10[:, 0]], q_db[nn10[:, 0]], t_true, q_true),
                  "shipped": medians(np.asarray(base_t), np.asarray(base_q), t_true, q_true)}
        for st in settings:
            sets = {"mined": [mined], "retr": [retr], "mined+retr": [mined, retr]}[st["pairs"]]
            a, b, t, q = (np.concatenate(x) for x in zip(*sets))
            for seed in (int(s) for s in args.seeds.split(",")):
                head, loss = train_head(f_db, a, b, t, q, st, scale, args.steps, seed, model.model.head_hidden)
                idx = nn10.reshape(-1)
                t_rel, q_rel, s_t = head(f_db[idx], np.repeat(f_q, 10, 0))
                tc, qc = geometry.compose_pose(t_db[idx], q_db[idx], t_rel, q_rel, frame=model.frame)
                tc, qc = np.asarray(tc).reshape(-1, 10, 3), np.asarray(qc).reshape(-1, 10, 4)
                mt, mq = geometry.mean_pose(tc, qc)
                out = dict(common, setting=st["name"], seed=seed, loss=loss,
                           refit=medians(tc[:, 0], qc[:, 0], t_true, q_true),
                           refit_top10=medians(np.asarray(mt), np.asarray(mq), t_true, q_true))
                if s_t is not None:  # how each signal ranks the translation error of the paper's row
                    err = np.asarray(geometry.translation_error(tc[:, 0], t_true))
                    dist = np.sqrt(((f_db[nn10[:, 0]] - f_q) ** 2).sum(-1))
                    out["spearman_s_t"] = float(scipy.stats.spearmanr(s_t.reshape(-1, 10)[:, 0], err)[0])
                    out["spearman_distance"] = float(scipy.stats.spearmanr(dist, err)[0])
                print(json.dumps(out), flush=True)
                print(f"{st['name']:12s} seed {seed}: refit {out['refit']['t']:.3f} m {out['refit']['r']:.2f} deg "
                      f"(shipped {common['shipped']['t']:.3f} m {common['shipped']['r']:.2f} deg), loss {loss:.3f}",
                      file=sys.stderr)


if __name__ == "__main__":
    main()
