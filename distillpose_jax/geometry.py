"""Quaternion, pose and frustum geometry (pure jnp, jittable, any leading batch shape).

Conventions (fixed for the whole project):

* Quaternions are (w, x, y, z), Hamilton product, unit norm; labels are canonical
  with w >= 0 (``quat_canonical``).
* Poses are camera-to-world, as in 7-Scenes ``pose.txt``: ``X_world = R X_cam + t``,
  so ``t`` is the camera centre in world coordinates (metres).
* Relative pose, as in the paper and NN-Net (world frame, the default)::

      t_rel = t_q - t_db          q_rel = q_db^-1 q_q
      t     = t_db + t_rel        q     = q_db q_rel

  The camera-frame variant (``frame="camera"``) uses ``t_rel = R_db^T (t_q - t_db)``
  and ``t = t_db + R_db t_rel``.
* Errors: translation ``||t_hat - t||`` (m); rotation ``2 acos(|q_hat . q|)`` (deg);
  the paper's angular distance ``alpha = 2 acos(|q_a . q_b|) / pi`` in [0, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

FRAMES = ("world", "camera")

def quat_mul(a, b):
    """Hamilton product ``a b`` of (..., 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = jnp.moveaxis(jnp.asarray(a), -1, 0)
    bw, bx, by, bz = jnp.moveaxis(jnp.asarray(b), -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q):
    """Conjugate (the inverse of a unit quaternion)."""
    q = jnp.asarray(q)
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q, eps: float = 1e-12):
    """Scale to unit norm; a zero quaternion maps to identity-free zeros / eps (finite)."""
    q = jnp.asarray(q)
    return q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), eps)


def quat_canonical(q):
    """Representative with w >= 0 (q and -q are the same rotation)."""
    q = jnp.asarray(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_to_rotmat(q):
    """(..., 4) unit quaternion -> (..., 3, 3) rotation matrix."""
    w, x, y, z = jnp.moveaxis(quat_normalize(q), -1, 0)
    r = jnp.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(r.shape[:-1] + (3, 3))


def rotmat_to_quat(r):
    """(..., 3, 3) rotation matrix -> canonical (..., 4) unit quaternion.

    Shepperd's method: of the four algebraically equivalent formulas the one with
    the largest pivot is used, so it stays accurate for every rotation, 180 degrees
    included (where the trace formula divides by ~0).
    """
    r = jnp.asarray(r)
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    # Each candidate is 4*q_k*q scaled; its k-th entry is 4 q_k^2 = 1 + (pivot).
    cand_w = jnp.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], axis=-1)
    cand_x = jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1)
    cand_y = jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], axis=-1)
    cand_z = jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], axis=-1)
    pivots = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    best = jnp.argmax(pivots, axis=-1)[..., None, None]
    cands = jnp.stack([cand_w, cand_x, cand_y, cand_z], axis=-2)
    q = jnp.take_along_axis(cands, best, axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def rotate(q, v):
    """Rotate (..., 3) vectors by (..., 4) unit quaternions."""
    return jnp.einsum("...ij,...j->...i", quat_to_rotmat(q), jnp.asarray(v))


def _check_frame(frame: str) -> None:
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")


def relative_pose(t_db, q_db, t_q, q_q, frame: str = "world"):
    """Label of the pair (database -> query): ``t_rel = t_q - t_db``, ``q_rel = q_db^-1 q_q``.

    ``frame="camera"`` expresses the translation in the database camera's frame,
    ``t_rel = R_db^T (t_q - t_db)``. The rotation is canonical (w >= 0).
    """
    _check_frame(frame)
    t_rel = jnp.asarray(t_q) - jnp.asarray(t_db)
    if frame == "camera":
        t_rel = rotate(quat_conj(q_db), t_rel)
    q_rel = quat_canonical(quat_mul(quat_conj(q_db), q_q))
    return t_rel, q_rel


def compose_pose(t_db, q_db, t_rel, q_rel, frame: str = "world"):
    """Apply a relative pose to the database pose: ``t = t_db + t_rel``, ``q = q_db q_rel``.

    ``q_rel`` is normalised first, so raw network outputs can be passed in.
    """
    _check_frame(frame)
    t_rel = jnp.asarray(t_rel)
    if frame == "camera":
        t_rel = rotate(q_db, t_rel)
    q = quat_canonical(quat_normalize(quat_mul(q_db, quat_normalize(q_rel))))
    return jnp.asarray(t_db) + t_rel, q


def invert_relative_pose(t_rel, q_rel, frame: str = "world"):
    """Label of the swapped pair (query -> database), exact.

    World frame: ``(-t_rel, conj(q_rel))``. Camera frame: ``t_rel`` is in the old
    database camera's frame; in the new reference (the old query) frame it becomes
    ``-R_rel^T t_rel``.
    """
    _check_frame(frame)
    t_rel = jnp.asarray(t_rel)
    q_inv = quat_canonical(quat_conj(q_rel))
    if frame == "camera":
        return -rotate(q_inv, t_rel), q_inv
    return -t_rel, q_inv


def quat_power(q, s):
    """``q^s`` for a unit quaternion: the rotation about the same axis by ``s`` times the angle (slerp from the
    identity), taking the short way (``q`` made canonical first). Exact at the identity and at ``s`` = 0 / 1."""
    q = quat_canonical(quat_normalize(jnp.asarray(q)))
    v = q[..., 1:]
    norm = jnp.linalg.norm(v, axis=-1, keepdims=True)
    half = jnp.arctan2(norm, q[..., :1])  # half the rotation angle, in [0, pi/2]
    safe = jnp.where(norm > 1e-12, norm, 1.0)
    axis = jnp.where(norm > 1e-12, v / safe, 0.0)
    return jnp.concatenate([jnp.cos(s * half), jnp.sin(s * half) * axis], -1)


def partial_relative_pose(t_rel, q_rel, step):
    """A fraction ``step`` in [0, 1] of a relative pose: ``(step t_rel, q_rel^step)``.

    Composed with the neighbour's pose it moves the answer that fraction of the way from the neighbour to the
    head's estimate: ``t = t_db + step t_rel`` (both frames, since composing is linear in ``t_rel``),
    ``q = q_db q_rel^step``. ``step = 1`` is the paper's pose; ``step = 0.5`` averages the two estimates.
    """
    return jnp.asarray(t_rel) * step, quat_power(q_rel, step)


def mean_pose(t, q):
    """Mean of K poses along axis -2: t (..., K, 3), q (..., K, 4) -> (..., 3), unit canonical (..., 4).

    The translation is the arithmetic mean. The rotation is the normalised sum of the quaternions after
    flipping each onto the first one's hemisphere (q and -q are one rotation): the chordal L2 mean, which
    equals the rotation-averaging optimum to second order in the spread and is exact for K = 1 and, for two
    rotations, gives their slerp midpoint.
    """
    t, q = jnp.asarray(t), jnp.asarray(q)
    sign = jnp.where(jnp.sum(q * q[..., :1, :], -1, keepdims=True) < 0, -1.0, 1.0)
    return jnp.mean(t, axis=-2), quat_canonical(quat_normalize(jnp.sum(sign * q, axis=-2)))


def translation_error(t_hat, t):
    """Euclidean distance ``||t_hat - t||`` (metres)."""
    return jnp.linalg.norm(jnp.asarray(t_hat) - jnp.asarray(t), axis=-1)


def _abs_dot(q_a, q_b):
    dot = jnp.abs(jnp.sum(quat_normalize(q_a) * quat_normalize(q_b), axis=-1))
    return jnp.clip(dot, 0.0, 1.0)


def rotation_error_deg(q_hat, q):
    """Rotation angle between two orientations, ``2 acos(|q_hat . q|)`` in degrees."""
    return jnp.degrees(2.0 * jnp.arccos(_abs_dot(q_hat, q)))


def angular_distance(q_a, q_b):
    """The paper's angular distance ``alpha = 2 acos(|q_a^T q_b|) / pi`` in [0, 1]."""
    return 2.0 * jnp.arccos(_abs_dot(q_a, q_b)) / jnp.pi


def pose_to_tq(pose):
    """(..., 4, 4) camera-to-world matrix -> (t (..., 3), canonical q (..., 4))."""
    pose = jnp.asarray(pose)
    return pose[..., :3, 3], rotmat_to_quat(pose[..., :3, :3])


def tq_to_pose(t, q):
    """(t, q) -> (..., 4, 4) camera-to-world matrix."""
    t = jnp.asarray(t)
    r = quat_to_rotmat(q)
    top = jnp.concatenate([r, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def overlap_from_sampled_depth(depth, pose_a, pose_b, K, image_size, stride, K_b=None):
    """``frustum_overlap`` for one pair given the already subsampled depth ``depth_a[::stride, ::stride]``.

    Mining keeps every frame's subsampled depth in memory and vmaps this over candidates. ``K`` is camera a's;
    ``K_b`` camera b's where the two differ (one camera per image; both on the same ``image_size`` grid).
    """
    K_b = K if K_b is None else K_b
    h, w = depth.shape
    vs, us = jnp.meshgrid(
        jnp.arange(h, dtype=jnp.float32) * stride, jnp.arange(w, dtype=jnp.float32) * stride, indexing="ij"
    )
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 0.0)
    k_inv = jnp.linalg.inv(K)
    # p_b = R_b^T (R_a d K^-1 x + t_a - t_b): the paper's equation with its missing parenthesis,
    # folded into one 3x3 map M = R_b^T R_a and offset R_b^T (t_a - t_b) so the per-pixel work is
    # elementwise (XLA fuses it into one loop; tiny batched matmuls were 10x slower on CPU).
    m = pose_b[:3, :3].T @ pose_a[:3, :3]
    off = pose_b[:3, :3].T @ (pose_a[:3, 3] - pose_b[:3, 3])
    ray = [k_inv[i, 0] * us + k_inv[i, 1] * vs + k_inv[i, 2] for i in range(3)]
    x_b = [d * (m[i, 0] * ray[0] + m[i, 1] * ray[1] + m[i, 2] * ray[2]) + off[i] for i in range(3)]
    proj = [K_b[i, 0] * x_b[0] + K_b[i, 1] * x_b[1] + K_b[i, 2] * x_b[2] for i in range(3)]
    z = x_b[2]
    safe = jnp.where(z > 1e-6, proj[2], 1.0)
    u = proj[0] / safe
    v = proj[1] / safe
    width, height = image_size
    # Pixel j covers [j - 0.5, j + 0.5): inside means landing on one of b's pixels.
    inside = (z > 1e-6) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5) & valid
    n_valid = jnp.sum(valid)
    return jnp.where(n_valid > 0, jnp.sum(inside) / jnp.maximum(n_valid, 1), 0.0)


def frustum_overlap(depth_a, pose_a, pose_b, K, image_size, stride: int = 8):
    """Fraction of the valid pixels of image a that reproject inside image b.

    ``p_b = R_b^T (R_a d K^-1 x + t_a - t_b)`` projected with ``K``; a pixel counts
    when its depth is valid (finite, > 0), ``p_b`` has positive depth and the
    projection lands on one of the pixels of ``image_size = (width, height)``
    (pixel centres at integer coordinates, each pixel 1 wide). Depth is in metres
    (invalid as 0 or non-finite), sampled every ``stride`` pixels. Poses are 4x4
    camera-to-world. Broadcasting over leading axes of ``depth_a``/``pose_a``/``pose_b``
    is done with vmap. The frustum distance of the paper is ``d = 1 - overlap``.
    """
    depth_a = jnp.asarray(depth_a, jnp.float32)
    pose_a = jnp.asarray(pose_a, jnp.float32)
    pose_b = jnp.asarray(pose_b, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    image_size = (int(image_size[0]), int(image_size[1]))
    stride = int(stride)
    fn = lambda d, pa, pb: overlap_from_sampled_depth(d[::stride, ::stride], pa, pb, K, image_size, stride)  # noqa: E731
    batch = jnp.broadcast_shapes(depth_a.shape[:-2], pose_a.shape[:-2], pose_b.shape[:-2])
    if not batch:
        return fn(depth_a, pose_a, pose_b)
    depth_a = jnp.broadcast_to(depth_a, batch + depth_a.shape[-2:]).reshape((-1,) + depth_a.shape[-2:])
    pose_a = jnp.broadcast_to(pose_a, batch + (4, 4)).reshape((-1, 4, 4))
    pose_b = jnp.broadcast_to(pose_b, batch + (4, 4)).reshape((-1, 4, 4))
    return jax.vmap(fn)(depth_a, pose_a, pose_b).reshape(batch)
