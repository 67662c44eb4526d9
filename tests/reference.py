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


def assert_localize_matches_reference(model, db, imgs):
    """``localize`` on each image and on the stack equals ``slow_localize``; returns (last single, batched)."""
    from distillpose_jax import localize, localize_batch

    batched = localize_batch(np.stack(imgs), db)
    for i, img in enumerate(imgs):
        t, q, idx, dist = slow_localize(model, db, img)
        single = localize(img, db)
        for p, j in ((single, None), (batched, i)):
            pick = (lambda a: a) if j is None else (lambda a, j=j: a[j])
            assert int(pick(p.index)) == idx and pick(p.name) == db.names[idx]
            np.testing.assert_allclose(pick(p.distance), dist, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(pick(p.t), t, atol=1e-4)
            assert float(G.rotation_error_deg(pick(p.q), q)) < 0.05
    return single, batched
