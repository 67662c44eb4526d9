"""Pose arithmetic in numpy, for the paths that run without JAX (the geometric path, its outputs, the evaluation's
sums): one pose at a time, with no device call. The batched, differentiable twins are in ``geometry`` (JAX).
"""

from __future__ import annotations

import numpy as np

# 'closer' weighs 10 cm like 10 deg, as the development scene's reference figures ("within 10 cm / 10 deg") do
SCORE_M = 0.1
SCORE_DEG = 10.0


def pose_score(t_err_m, r_err_deg):
    """One number for 'closer' (lower is better): ``t / SCORE_M + r / SCORE_DEG``; used by the head gain, seed
    selection and the geometric path's frames nearest a pose."""
    return np.asarray(t_err_m) / SCORE_M + np.asarray(r_err_deg) / SCORE_DEG


def pose_errors(t, q, t_true, q_true):
    """The error of each pose (rows of ``t`` (N, 3), ``q`` (N, 4)) against the true ones (rows, or one pose
    broadcast): ``||t - t_true||`` in metres and ``2 acos |q . q_true|`` in degrees, in float64."""
    cos = np.clip(np.abs(np.sum(np.asarray(q, np.float64) * q_true, -1)), 0, 1)
    return np.linalg.norm(np.asarray(t, np.float64) - t_true, axis=-1), np.degrees(2 * np.arccos(cos))


def quaternion_of_rotation_vector(rvec: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0, of the rotation by |rvec| about rvec."""
    theta = float(np.linalg.norm(rvec))
    axis = rvec / theta if theta > 0 else np.zeros(3)
    q = np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * axis])
    return q if q[0] >= 0 else -q


def rotation_of_quaternion(q: np.ndarray) -> np.ndarray:
    """The 3x3 rotation of a unit quaternion (w, x, y, z): ``geometry.quat_to_rotmat`` for one pose in numpy."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
