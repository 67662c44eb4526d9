"""What a capture's poses say about its scene without depth: how far the cameras stand from what they look at.

Where the optical axes of two cameras that look at the same thing pass closest, that thing is; the distance along
each axis to that place is the camera-to-subject distance. The median over many pairs is robust to pairs that look
at different things (their axes meet behind a camera, or nowhere near). Scale-free: the answer is in the poses'
own units, metres or a reconstruction's.
"""

from __future__ import annotations

import numpy as np

MIN_ANGLE_DEG = 5.0  # axes closer to parallel than this meet too far away to say anything
MAX_ANGLE_DEG = 90.0
MAX_PAIRS = 5000
SEED = 0


def subject_distance(poses: np.ndarray) -> float | None:
    """Median distance from camera to where optical axes meet (camera-to-world poses (N, 4, 4), z forward), over
    up to ``MAX_PAIRS`` pairs whose axes differ by 5-90 deg and meet in front of both; None where no pair does
    (every camera looks the same way)."""
    p = np.asarray(poses, np.float64)
    if p.ndim != 3 or len(p) < 2:
        return None
    c, d = p[:, :3, 3], p[:, :3, 2]
    n = len(p)
    rng = np.random.default_rng(SEED)
    if n * (n - 1) // 2 <= MAX_PAIRS:
        i, j = np.triu_indices(n, 1)
    else:
        i, j = rng.integers(0, n, MAX_PAIRS), rng.integers(0, n, MAX_PAIRS)
    cos = np.clip(np.sum(d[i] * d[j], 1), -1, 1)
    ang = np.degrees(np.arccos(cos))
    keep = (ang >= MIN_ANGLE_DEG) & (ang <= MAX_ANGLE_DEG)
    i, j, cos = i[keep], j[keep], cos[keep]
    if not len(i):
        return None
    w = c[i] - c[j]  # closest points of c_i + s d_i and c_j + t d_j
    a, b = np.sum(d[i] * w, 1), np.sum(d[j] * w, 1)
    den = 1 - cos ** 2
    s = (cos * b - a) / den
    t = (b - cos * a) / den
    front = (s > 0) & (t > 0)
    if not np.any(front):
        return None
    return float(np.median(np.concatenate([s[front], t[front]])))
