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

import jax.numpy as jnp
import numpy as np

from distillpose_jax import geometry
from distillpose_jax.inference import confidence
from distillpose_jax.inference.database import DeviceArrays, Pose
from distillpose_jax.inference.model import LocalizeError
from distillpose_jax.inference.search import nearest_neighbours

K_NEIGHBOURS = 5
TRANSLATION_INLIER_DEG = 10.0
ROTATION_INLIER_DEG = 20.0


def _pair_indices(k: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = zip(*itertools.combinations(range(k), 2)) if k > 1 else ((), ())
    return np.asarray(i, int), np.asarray(j, int)


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def filter_translation_batch(centres: np.ndarray, t_rel: np.ndarray, thr_deg: float = TRANSLATION_INLIER_DEG,
                             eps: float = 1e-6):
    """Camera centres from (B, k, 3) neighbour centres and world-frame relative translations, all queries at once.

    Every pair (i, j) of rays c + s d gives the midpoint of their shortest segment as a hypothesis
    (pairs whose determinant a c - b^2, sin^2 of the angle between the unit directions, is below
    ``eps``, i.e. near-parallel rays, give none); a
    hypothesis h counts neighbour m as an inlier when d_m is within ``thr_deg`` (sign-agnostic) of
    h - c_m; the hypotheses with the most inliers are averaged. Returns (centres (B, 3), inliers (B,),
    ok (B,)): ``ok`` is False where no hypothesis has two or more inliers (the caller falls back).
    """
    centres, t_rel = np.asarray(centres, np.float64), np.asarray(t_rel, np.float64)
    I, J = _pair_indices(centres.shape[1])
    b = centres.shape[0]
    if len(I) == 0:
        return np.zeros((b, 3)), np.zeros(b, int), np.zeros(b, bool)
    dirs = _unit(t_rel)
    c1, d1, c2, d2 = centres[:, I], dirs[:, I], centres[:, J], dirs[:, J]  # (B, P, 3)
    w = c1 - c2
    a, bb, c = (np.sum(x * y, -1) for x, y in ((d1, d1), (d1, d2), (d2, d2)))
    d, e = np.sum(d1 * w, -1), np.sum(d2 * w, -1)
    den = a * c - bb * bb
    valid = den >= eps
    den = np.where(valid, den, 1.0)
    s = (bb * e - c * d) / den
    u = (a * e - bb * d) / den
    hyp = 0.5 * ((c1 + s[..., None] * d1) + (c2 + u[..., None] * d2))  # (B, P, 3)
    to_h = hyp[:, :, None, :] - centres[:, None, :, :]  # (B, P, k, 3)
    cos = np.abs(np.sum(dirs[:, None] * to_h, -1)) / np.maximum(
        np.linalg.norm(dirs, axis=-1)[:, None] * np.linalg.norm(to_h, axis=-1), 1e-12)
    inliers = np.degrees(np.arccos(np.minimum(cos, 1.0))) < thr_deg
    counts = np.where(valid, inliers.sum(-1), 0)  # (B, P)
    best = counts.max(-1)
    chosen = (counts == best[:, None]) & valid
    t = np.sum(hyp * chosen[..., None], 1) / np.maximum(chosen.sum(-1, keepdims=True), 1)
    ok = best >= 2
    return t, np.where(ok, best, 0), ok


def filter_translation(centres: np.ndarray, t_rel: np.ndarray, thr_deg: float = TRANSLATION_INLIER_DEG):
    """One query: camera centre from k neighbour centres (k, 3) and their relative translations (k, 3).

    Returns (centre or None when degenerate, number of inliers).
    """
    t, n, ok = filter_translation_batch(np.asarray(centres)[None], np.asarray(t_rel)[None], thr_deg)
    return (t[0] if ok[0] else None), int(n[0])


def average_quaternions(qs: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Mean rotation of nearby unit quaternions (..., k, 4): align signs to the first member, average, normalise.

    ``weights`` (..., k) in {0, 1} selects the members; the first member is the first with weight 1.
    """
    qs = np.asarray(qs, np.float64)
    w = np.ones(qs.shape[:-1]) if weights is None else np.asarray(weights, np.float64)
    ref = np.take_along_axis(qs, np.argmax(w > 0, -1)[..., None, None], -2)  # (..., 1, 4)
    signs = np.where(np.sum(qs * ref, -1) < 0, -1.0, 1.0)
    m = np.sum(qs * (signs * w)[..., None], -2)
    m = m / np.linalg.norm(m, axis=-1, keepdims=True)
    return np.where(m[..., :1] < 0, -m, m)


def filter_rotation_batch(qs: np.ndarray, thr_deg: float = ROTATION_INLIER_DEG):
    """Rotations from (B, k, 4) absolute rotation hypotheses: the mean of the largest consensus.

    Each hypothesis is itself a rotation; its inliers are the hypotheses within ``thr_deg`` of it, and
    the inlier sets of all max-consensus hypotheses are averaged. Returns (q (B, 4), inliers (B,), ok (B,)).
    """
    qs = np.asarray(qs, np.float64)
    inliers = np.asarray(geometry.rotation_error_deg(qs[:, :, None], qs[:, None])) < thr_deg
    counts = inliers.sum(-1)  # (B, k)
    best = counts.max(-1)
    members = counts == best[:, None]
    ok = best >= 2
    return average_quaternions(qs, members), np.where(ok, best, 1), ok


def filter_rotation(qs: np.ndarray, thr_deg: float = ROTATION_INLIER_DEG):
    """One query: rotation from k absolute rotation hypotheses (k, 4); (None, 1) without consensus."""
    q, n, ok = filter_rotation_batch(np.asarray(qs)[None], thr_deg)
    return (q[0] if ok[0] else None), int(n[0])


def filter_poses_batch(db_t, db_q, t_rel, q_rel):
    """NN-Net's poses from (B, k, .) neighbour poses and relative predictions (world frame), vectorised.

    Without consensus a query falls back to its nearest neighbour's composed pose (as DistillPose).
    """
    t_hyp, q_hyp = (np.asarray(a) for a in geometry.compose_pose(db_t, db_q, t_rel, q_rel))
    t, _, ok_t = filter_translation_batch(db_t, t_rel)
    q, _, ok_q = filter_rotation_batch(q_hyp)
    return np.where(ok_t[:, None], t, t_hyp[:, 0]), np.where(ok_q[:, None], q, q_hyp[:, 0])


def filter_poses(db_t, db_q, t_rel, q_rel):
    """One query's NN-Net pose from k neighbours' poses and relative predictions; see the module doc."""
    t, q = filter_poses_batch(*(np.asarray(a)[None] for a in (db_t, db_q, t_rel, q_rel)))
    return t[0], q[0]


def localize_nnnet(images: np.ndarray, db, model, arrays: DeviceArrays, k: int = K_NEIGHBOURS, embed=None):
    """Batched NN-Net localisation; ``model`` is a layerwise model at layer 4 (its descriptors fill ``db``,
    on the device as ``arrays``). ``embed``: images -> descriptors (ONNX Runtime, as DistillPose's fast path
    can use); default the model's JAX encoder.
    """
    if model.frame != "world":
        raise LocalizeError("NN-Net's filtering triangulates world-frame directions: use a world-frame model")
    k = min(k, len(db))
    desc, desc_sq, _, _, cal = arrays
    f_q = model.embed(images) if embed is None else jnp.asarray(embed(images), jnp.float32)
    idx, dist = (np.asarray(a) for a in nearest_neighbours(f_q, desc, desc_sq, k))
    b = len(images)
    f_db = desc[jnp.asarray(idx.reshape(-1))]
    t_rel, q_rel = (np.asarray(a).reshape(b, k, -1) for a in model.relative(f_db, jnp.repeat(f_q, k, axis=0)))
    t, q = filter_poses_batch(db.t[idx], db.q[idx], t_rel, q_rel)
    first = idx[:, 0]
    return Pose(t.astype(np.float32), q.astype(np.float32), first, [db.names[j] for j in first], dist[:, 0], db.t[first],
                db.q[first], np.asarray(confidence.confidence(dist[:, 0], cal)))
