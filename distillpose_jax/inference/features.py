"""Local features of the geometric path: OpenCV ORB keypoints and Hamming matching with Lowe's ratio test.

One feature set for the database and the queries (``FEATURES``, recorded in a database and checked on load):
ORB, 2,000 keypoints of the grey image at its full resolution (upsampled to ``MIN_WIDTH`` where narrower). ORB, not SIFT: the query's keypoints are the
floor of a query's time (about 6.6 ms at 640x480 on 2 cores against about 110 ms for SIFT), and on fold a of the
development recording SIFT gave no better PnP (docs/history.md, "Geometry after retrieval").
"""

from __future__ import annotations

import cv2
import numpy as np

from distillpose_jax.errors import LocalizeError

FEATURES = "orb-2000-w640"
N_FEATURES = 2000
# ORB's 31 px patch and 8-level pyramid are sized for images about this wide: a narrower image is detected
# upsampled to this width (bicubic) and its keypoints scaled back. On 160x120 synthetic renders PnP went from no
# query solved (17 keypoints a frame) to 0.062 m, 1.30 deg (x4; x2: 0.162 m); images this wide or wider as before.
MIN_WIDTH = 640
RATIO = 0.8  # Lowe's ratio test
# ORB describes a 31 px patch and skips keypoints nearer the border than that: smaller images have none.
MIN_SIDE = 2 * 31 + 1


def keypoints(image_rgb: np.ndarray, n_features: int = N_FEATURES) -> tuple[np.ndarray, np.ndarray | None]:
    """ORB keypoints (M, 2) in pixels and descriptors (M, 32) uint8 (None where the image has none, as an image
    smaller than ORB's patch has)."""
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise LocalizeError(f"PnP needs uint8 RGB images (H, W, 3), got {img.dtype} {img.shape}")
    if min(img.shape[:2]) < MIN_SIDE:
        return np.zeros((0, 2), np.float32), None
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if w < MIN_WIDTH:
        grey = cv2.resize(grey, (MIN_WIDTH, round(h * MIN_WIDTH / w)), interpolation=cv2.INTER_CUBIC)
    kps, desc = cv2.ORB_create(n_features).detectAndCompute(grey, None)
    uv = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    if w < MIN_WIDTH:  # pixel centres: x_small = (x_big + 0.5) * w / W - 0.5
        uv = (uv + 0.5) * np.array([w / grey.shape[1], h / grey.shape[0]], np.float32) - 0.5
    return uv, desc


def ratio_matches(desc_q: np.ndarray | None, desc_db: np.ndarray | None, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) (query, database) keypoint indices whose nearest database descriptor is nearer than ``ratio``
    times the second nearest (Lowe's test), brute-force Hamming."""
    if desc_q is None or desc_db is None or len(desc_q) < 2 or len(desc_db) < 2:
        return np.zeros((0, 2), np.int64)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_q, desc_db, k=2)
    out = [(m.queryIdx, m.trainIdx) for m, n in (p for p in pairs if len(p) == 2) if m.distance < ratio * n.distance]
    return np.array(out, np.int64).reshape(-1, 2)


def node_matches(desc_q: np.ndarray, node_q: np.ndarray, desc_db: np.ndarray, node_db: np.ndarray,
                 ratio: float = RATIO) -> np.ndarray:
    """``ratio_matches`` with each query descriptor compared only with the database descriptors of its own node
    of the vocabulary (``node_q``, ``node_db``: integer node ids; DBoW2's direct index, as ORB-SLAM matches), in
    one vectorised pass of exact Hamming distances. A query descriptor whose node holds fewer than two database
    descriptors is not matched: Lowe's test has nothing to compare it with."""
    if desc_q is None or desc_db is None or len(desc_q) == 0 or len(desc_db) < 2:
        return np.zeros((0, 2), np.int64)
    n_nodes = int(max(node_q.max(), node_db.max())) + 1
    order = np.argsort(node_db, kind="stable")
    count = np.bincount(node_db, minlength=n_nodes)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    per_q = count[node_q]
    keep_q = np.flatnonzero(per_q >= 2)
    if not len(keep_q):
        return np.zeros((0, 2), np.int64)
    per_q = per_q[keep_q]
    seg = np.concatenate([[0], np.cumsum(per_q)[:-1]])
    total = int(per_q.sum())
    qi = np.repeat(keep_q, per_q)
    within = np.arange(total) - np.repeat(seg, per_q)
    dj = order[np.repeat(start[node_q[keep_q]], per_q) + within]
    # 64-bit words as contiguous columns: four 1-D gathers are several times faster than one of rows
    a = np.ascontiguousarray(np.ascontiguousarray(desc_q).view(np.uint64).T)
    b = np.ascontiguousarray(np.ascontiguousarray(desc_db).view(np.uint64).T)
    dist = np.bitwise_count(a[0][qi] ^ b[0][dj]).astype(np.int32)
    for w in range(1, 4):
        dist += np.bitwise_count(a[w][qi] ^ b[w][dj])
    best = np.minimum.reduceat(dist, seg)
    first = np.flatnonzero(dist == np.repeat(best, per_q))
    first = first[np.concatenate([[True], qi[first][1:] != qi[first][:-1]])]  # the first minimum of each query
    masked = dist.copy()
    masked[first] = np.iinfo(np.int32).max
    second = np.minimum.reduceat(masked, seg)
    ok = best < ratio * second
    return np.stack([keep_q[ok], dj[first][ok]], 1).astype(np.int64)
