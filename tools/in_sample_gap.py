"""How much a trained head memorises: its error on its own training frames against its error on unseen queries.

    python tools/in_sample_gap.py --workdir out/fold-a-s0/finetune-PL+PA+H [--data /tmp/folds/a] [--window 30]

Every training frame is a query against the other training frames, leaving out the ``window`` frames on either
side of it in its own sequence (its near-duplicates, which the unseen queries do not have), by the model's own
descriptor (the nearest); the scene's test frames are queries against all training frames, as ``localize`` runs
them. For both: the medians of the neighbour's error and of the head's (the paper's composition, in the model's
label frame), and the head's translation over its neighbour's (below 1: the head improves its neighbour). A head
that learnt relative pose has about the same ratio on both; one that learnt the training frames' poses is far
better on them (docs/history.md, "Why the head hurts on unseen frames: it memorises"). Nothing here is part of the
package.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax import geometry

from distillpose_jax.infra import atomic  # noqa: E402
from distillpose_jax.cli.common import scenes_for  # noqa: E402
from distillpose_jax.data.sevenscenes import load_color  # noqa: E402
from distillpose_jax.inference import build_database, load_model, localize  # noqa: E402


def medians(t_hat, q_hat, t, q) -> tuple[float, float]:
    return (float(np.median(np.asarray(geometry.translation_error(t_hat, t)))),
            float(np.median(np.asarray(geometry.rotation_error_deg(q_hat, q)))))


def in_sample(model, db, frames, window: int):
    """(neighbour's t, q; head's t, q) of each training frame against the others outside its window."""
    d = np.asarray(db.descriptors, np.float64)
    dist = np.sum(d * d, 1)[:, None] + np.sum(d * d, 1)[None] - 2 * d @ d.T
    seq = np.array([f.sequence for f in frames])
    idx = np.array([f.index for f in frames])
    near = (seq[:, None] == seq[None]) & (np.abs(idx[:, None] - idx[None]) <= window)
    dist[near] = np.inf
    j = np.argmin(dist, axis=1)
    t_rel, q_rel = model.relative(db.descriptors[j], db.descriptors)
    t_hat, q_hat = geometry.compose_pose(db.t[j], db.q[j], np.asarray(t_rel), np.asarray(q_rel), model.frame)
    return db.t[j], db.q[j], np.asarray(t_hat), np.asarray(q_hat)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True, help="a fine-tuned workdir (L1)")
    ap.add_argument("--data", help="its dataset (default: the one it was trained on)")
    ap.add_argument("--window", type=int, default=30, help="frames left out on either side of a training query")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    _, scenes, _ = scenes_for(args.workdir, args.data)
    model = load_model(args.workdir)
    out = {}
    for name, scene in scenes.items():
        db = build_database(model, scene.train, progress=False)
        t_true, q_true = db.t, db.q
        nb_t, nb_q, hd_t, hd_q = in_sample(model, db, scene.train, args.window)
        pose = localize(np.stack([load_color(f.color_path) for f in scene.test]), db)
        tt, qt = np.stack([f.t for f in scene.test]), np.stack([f.q for f in scene.test])
        r = {"training frames": {"neighbour": medians(nb_t, nb_q, t_true, q_true), "head": medians(hd_t, hd_q, t_true, q_true)},
             "unseen queries": {"neighbour": medians(pose.neighbour_t, pose.neighbour_q, tt, qt),
                                "head": medians(pose.t, pose.q, tt, qt)}}
        for v in r.values():
            v["t_ratio"] = v["head"][0] / v["neighbour"][0]
        out[name] = r
        for kind, v in r.items():
            print(f"{name} {kind}: neighbour {v['neighbour'][0]:.3f} m, {v['neighbour'][1]:.2f} deg; head "
                  f"{v['head'][0]:.3f} m, {v['head'][1]:.2f} deg; t ratio {v['t_ratio']:.2f}")
    if args.json:
        atomic.write_json(args.json, out, indent=1)


if __name__ == "__main__":
    main()
