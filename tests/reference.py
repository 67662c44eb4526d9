"""Slow, obviously correct reference implementations that tests compare the fast paths with."""

import jax.numpy as jnp
import numpy as np

from distillpose_jax import geometry as G
from distillpose_jax.inference import preprocess


def slow_localize(model, db, image):
    """Explicit loop: encode, scan every database entry, P1, compose."""
    f_q = np.asarray(model.embed(preprocess(image, model.image_size)))[0]
    best, best_d = -1, np.inf
    for i, d in enumerate(db.descriptors):
        dist = np.sqrt(np.sum((d - f_q) ** 2))
        if dist < best_d:
            best, best_d = i, dist
    t_rel, q_rel = model.relative(jnp.asarray(db.descriptors[best : best + 1]), jnp.asarray(f_q[None]))
    t = db.t[best] + np.asarray(t_rel)[0]
    q = np.asarray(G.quat_mul(db.q[best], G.quat_normalize(np.asarray(q_rel)[0])))
    return t, q, best, best_d
