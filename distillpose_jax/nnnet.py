"""NN-Net's inference (Laskar et al. 2017), the paper's comparison row, on the pretrained layerwise model.

Stage-4 (512-d) descriptors, k = 5 nearest neighbours, relative poses from P4, then pose filtering:

* translation: neighbour i has camera centre c_i and predicts the world-frame
  direction d_i = t_rel_i / |t_rel_i| towards the query. Camera-centre hypotheses
  are the midpoint triangulations of the 10 pairs of rays (c_i, d_i); a
  hypothesis h has as inliers the neighbours whose direction is within 10 degrees
  (sign-agnostic) of the direction from c_i to h; the hypotheses with the most
  inliers are averaged.
* rotation: neighbour i gives R_i = R_db_i dR_i; its inliers are the neighbours
  whose rotation is within 20 degrees of it; the hypotheses with the most inliers
  are averaged (sign-aligned quaternion mean).
* parallel rays, or no hypothesis with two or more inliers, fall back to the best
  single neighbour (the nearest one, composed as in DistillPose).
"""

from __future__ import annotations

import itertools

import numpy as np

from distillpose_jax import geometry as G

K_NEIGHBOURS = 5
TRANSLATION_INLIER_DEG = 10.0
ROTATION_INLIER_DEG = 20.0


def _midpoint(c1, d1, c2, d2, eps: float = 1e-6):
    """Midpoint of the shortest segment between lines c1 + s d1 and c2 + u d2 (None when parallel)."""
    w = c1 - c2
    a, b, c = d1 @ d1, d1 @ d2, d2 @ d2
    d, e = d1 @ w, d2 @ w
    den = a * c - b * b
    if den < eps:
        return None
    s = (b * e - c * d) / den
    u = (a * e - b * d) / den
    return 0.5 * ((c1 + s * d1) + (c2 + u * d2))


def _angle_deg(u, v):
    cos = abs(float(u @ v)) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12)
    return float(np.degrees(np.arccos(min(cos, 1.0))))


def filter_translation(centres: np.ndarray, t_rel: np.ndarray, thr_deg: float = TRANSLATION_INLIER_DEG):
    """Camera centre from k neighbour centres (k, 3) and their world-frame relative translations (k, 3).

    Returns (centre or None when degenerate, number of inliers).
    """
    dirs = t_rel / np.maximum(np.linalg.norm(t_rel, axis=-1, keepdims=True), 1e-12)
    hyps, counts = [], []
    for i, j in itertools.combinations(range(len(centres)), 2):
        h = _midpoint(centres[i], dirs[i], centres[j], dirs[j])
        if h is None:
            continue
        n = sum(_angle_deg(dirs[m], h - centres[m]) < thr_deg for m in range(len(centres)))
        hyps.append(h)
        counts.append(n)
    if not hyps or max(counts) < 2:
        return None, 0
    best = max(counts)
    return np.mean([h for h, n in zip(hyps, counts) if n == best], axis=0), best


def average_quaternions(qs: np.ndarray) -> np.ndarray:
    """Mean rotation of nearby unit quaternions: align signs to the first, average, normalise."""
    qs = np.asarray(qs, np.float64)
    signs = np.where(qs @ qs[0] < 0, -1.0, 1.0)[:, None]
    m = np.sum(qs * signs, 0)
    m /= np.linalg.norm(m)
    return m if m[0] >= 0 else -m


def filter_rotation(qs: np.ndarray, thr_deg: float = ROTATION_INLIER_DEG):
    """Rotation from k absolute rotation hypotheses (k, 4): mean of the largest consensus."""
    err = np.asarray(G.rotation_error_deg(qs[:, None], qs[None]))
    inliers = err < thr_deg
    counts = inliers.sum(1)
    best = counts.max()
    if best < 2:
        return None, 1
    # Average the inlier sets of all max-consensus hypotheses (each hypothesis is itself a rotation).
    members = np.nonzero(counts == best)[0]
    return average_quaternions(qs[members]), int(best)


def filter_poses(db_t, db_q, t_rel, q_rel):
    """NN-Net's pose from k neighbours' poses and relative predictions (world frame); see the module doc."""
    # Every neighbour's composed pose: the rotation hypotheses, and the nearest one as the fallback.
    t_hyp, q_hyp = (np.asarray(a) for a in G.compose_pose(db_t, db_q, t_rel, q_rel))
    t, _ = filter_translation(db_t, t_rel)
    q, _ = filter_rotation(q_hyp)
    return (t_hyp[0] if t is None else t), (q_hyp[0] if q is None else q)


def localize_nnnet(images: np.ndarray, db, model, k: int = K_NEIGHBOURS):
    """Batched NN-Net localisation; ``model`` is a layerwise model at layer 4 (its descriptors fill ``db``)."""
    import jax.numpy as jnp

    from distillpose_jax.localization import LocalizeError, Pose, _db_arrays, nearest_neighbours

    if model.frame != "world":
        raise LocalizeError("NN-Net's filtering triangulates world-frame directions: use a world-frame model")
    k = min(k, len(db))
    desc, desc_sq, _, _ = _db_arrays(db)
    f_q = model.embed(images)
    idx, dist = (np.asarray(a) for a in nearest_neighbours(f_q, desc, desc_sq, k))
    b = len(images)
    f_db = desc[jnp.asarray(idx.reshape(-1))]
    t_rel, q_rel = (np.asarray(a).reshape(b, k, -1) for a in model.relative(f_db, jnp.repeat(f_q, k, axis=0)))
    ts, qs = [], []
    for i in range(b):
        t, q = filter_poses(db.t[idx[i]], db.q[idx[i]], t_rel[i], q_rel[i])
        ts.append(t)
        qs.append(q)
    first = idx[:, 0]
    return Pose(np.stack(ts), np.stack(qs), first, [db.names[j] for j in first], dist[:, 0], db.t[first], db.q[first])
