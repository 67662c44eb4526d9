"""The head on both orders of the pair: t_rel = (h(db, q) - h(q, db)) / 2 (world frame; exact for the swapped-pair
labels the head is trained with), rotation from h(db, q); one neighbour. docs/results.md, "Unseen frames".

    python tools/symmetric_head_probe.py FOLDS_DIR RUNS_DIR a-s0 b-s0 ...   (RUNS_DIR/fold-a-s0/finetune-PL+PA+H)
"""
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from distillpose_jax import geometry  # noqa: E402
from distillpose_jax.data.images import network_images  # noqa: E402
from distillpose_jax.data.pipeline import ImageStore  # noqa: E402
from distillpose_jax.data.sevenscenes import load_dataset  # noqa: E402
from distillpose_jax.inference import load_model, preprocess  # noqa: E402
from distillpose_jax.inference.search import nearest_neighbours  # noqa: E402

folds_dir, runs_dir = sys.argv[1], sys.argv[2]

out = {}
for run in sys.argv[3:]:
    f, s = run.split("-")
    m = load_model(os.path.join(runs_dir, f"fold-{run}", "finetune-PL+PA+H"))
    sc = load_dataset(os.path.join(folds_dir, f))["redkitchen"]
    store = ImageStore({"redkitchen": sc}, m.image_size, progress=False)
    fd = np.asarray(m.embed(preprocess(network_images(sc.train, m.image_size, store), m.image_size)))
    fq = np.asarray(m.embed(preprocess(network_images(sc.test, m.image_size, store), m.image_size)))
    td = np.stack([x.t for x in sc.train]); qd = np.stack([x.q for x in sc.train])
    tq = np.stack([x.t for x in sc.test]); qq = np.stack([x.q for x in sc.test])
    desc = jnp.asarray(fd)
    i = np.asarray(nearest_neighbours(jnp.asarray(fq), desc, jnp.sum(desc * desc, -1))[0][:, 0])
    t1, q1 = (np.asarray(a) for a in m.relative(jnp.asarray(fd[i]), jnp.asarray(fq)))
    t2, _ = (np.asarray(a) for a in m.relative(jnp.asarray(fq), jnp.asarray(fd[i])))
    res = {}
    for name, trel in (("plain", t1), ("symmetric", (t1 - t2) / 2)):
        t, q = (np.asarray(a) for a in geometry.compose_pose(td[i], qd[i], trel, q1))
        et = np.asarray(geometry.translation_error(t, tq)); er = np.asarray(geometry.rotation_error_deg(q, qq))
        res[name] = (float(np.median(et)), float(np.median(er)), float(np.mean((et <= .1) & (er <= 10))), float(np.mean((et <= .25) & (er <= 10))))
    out[run] = res
    print(run, {k: tuple(round(x, 3) for x in v) for k, v in res.items()}, flush=True)
print(json.dumps(out))
