"""Local features of the geometric path: OpenCV ORB keypoints and Hamming matching with Lowe's ratio test.

One feature set for the database and the queries (``FEATURES``, recorded in a database and checked on load):
ORB, 2,000 keypoints of the grey image at its full resolution (upsampled to ``MIN_WIDTH`` where narrower). ORB, not
SIFT: the query's keypoints are the floor of a query's time, SIFT's many times ORB's, and SIFT gave no better PnP
(docs/history.md, "Geometry after retrieval").
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np

from distillpose_jax.infra.errors import LocalizeError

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
    # OpenCV's own conversion: the same float32 coordinates as reading each KeyPoint.pt, without a Python loop
    uv = np.asarray(cv2.KeyPoint_convert(kps) if len(kps) else (), np.float32).reshape(-1, 2)
    if w < MIN_WIDTH:  # pixel centres: x_small = (x_big + 0.5) * w / W - 0.5
        uv = (uv + 0.5) * np.array([w / grey.shape[1], h / grey.shape[0]], np.float32) - 0.5
    return uv, desc


def ratio_matches(desc_q: np.ndarray | None, desc_db: np.ndarray | None, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) (query, database) keypoint indices whose nearest database descriptor is nearer than ``ratio``
    times the second nearest (Lowe's test), brute-force Hamming, in query order. OpenCV's ``batchDistance``
    returns the two nearest as arrays, where ``BFMatcher.knnMatch`` builds a Python object per match (a third of
    a frame pair's matching time; the same matches: a match that passes the test has a unique nearest)."""
    if desc_q is None or desc_db is None or len(desc_q) < 2 or len(desc_db) < 2:
        return np.zeros((0, 2), np.int64)
    dist, nearest = cv2.batchDistance(desc_q, desc_db, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    q = np.flatnonzero(dist[:, 0] < ratio * dist[:, 1])
    return np.stack([q, nearest[q, 0]], axis=1).astype(np.int64)


@dataclasses.dataclass
class NodeTable:
    """A database's keypoints grouped by (frame, vocabulary node), once per database, for ``node_matches``:
    ``order`` lists every keypoint by (frame, node), stably (within a node in the frame's own order), ``count`` /
    ``start`` give each (frame, node) group's size and first position in it (index ``frame * n_nodes + node``).
    Frame i's keypoints hold positions ``offsets[i]:offsets[i+1]`` of ``order``. The descriptors stay where they
    are (``descriptors``, possibly memory-mapped from the database file): a match gathers only its frames' ones,
    in this order, as contiguous 64-bit columns (``columns``), so the table costs 4 bytes a keypoint, not a
    second copy of every descriptor (docs/benchmarks.md, "Matching by node" and "The geometric path at scale")."""

    n_nodes: int
    offsets: np.ndarray
    order: np.ndarray
    count: np.ndarray
    start: np.ndarray
    descriptors: np.ndarray

    @classmethod
    def build(cls, descriptors: np.ndarray, nodes: np.ndarray, offsets: np.ndarray, n_nodes: int) -> "NodeTable":
        """From every keypoint's descriptor (M, 32) uint8, its node (M,) in [0, n_nodes) and the frames' keypoint
        ``offsets`` (N + 1,)."""
        offsets = np.asarray(offsets, np.int64)
        frame_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
        key = frame_of * n_nodes + np.asarray(nodes, np.int64)
        index_type = np.int32 if len(key) < 2 ** 31 else np.int64
        order = np.argsort(key, kind="stable").astype(index_type)
        count = np.bincount(key, minlength=(len(offsets) - 1) * n_nodes).astype(index_type)
        start = np.concatenate([[0], np.cumsum(count, dtype=np.int64)[:-1]])
        return cls(n_nodes, offsets, order, count, start, np.asarray(descriptors, np.uint8).reshape(-1, 32))

    def columns(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cols (4, m) uint64, base (len(frames),)): the descriptors of ``frames`` (distinct) in table order, as
        four contiguous 64-bit columns; frame ``frames[k]``'s table position p is column position
        ``p - offsets[frames[k]] + base[k]``."""
        sizes = self.offsets[frames + 1] - self.offsets[frames]
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        where = np.repeat(self.offsets[frames] - base, sizes) + np.arange(int(sizes.sum()))
        rows = np.ascontiguousarray(self.descriptors[self.order[where]])
        return np.ascontiguousarray(rows.view(np.uint64).T), base


def node_matches(desc_q: np.ndarray | None, node_q: np.ndarray, table: NodeTable, frames: Sequence[int],
                 ratio: float = RATIO) -> list[np.ndarray]:
    """Per database frame of ``frames``, its (M, 2) (query, frame keypoint) matches: ``ratio_matches`` with each
    query descriptor compared only with the frame's descriptors of its own node of the vocabulary (``node_q``
    (M,); the table's nodes: DBoW2's direct index, as ORB-SLAM matches), all frames in one vectorised pass of
    exact Hamming distances. ``node_q`` (M, r): each query descriptor searches r distinct nodes (its nearest
    ones: fewer matches lost across a node's border). A query descriptor whose nodes hold fewer than two of a
    frame's descriptors is not matched with that frame: Lowe's test has nothing to compare it with. One pass
    over a solve's frames, not one per frame: about a third less time for 6 frames, the same matches
    (docs/benchmarks.md, "Matching by node")."""
    frames = np.asarray(frames, np.int64).reshape(-1)
    empty = [np.zeros((0, 2), np.int64) for _ in frames]
    if desc_q is None or len(desc_q) == 0 or not len(frames):
        return empty
    nq = len(desc_q)
    node_q = np.asarray(node_q, np.int64)
    node_q = node_q[:, None] if node_q.ndim == 1 else node_q
    if len(node_q) != nq or (nq and not 0 <= int(np.min(node_q)) <= int(np.max(node_q)) < table.n_nodes):
        raise ValueError(f"node_matches: {nq} query descriptors need as many nodes in [0, {table.n_nodes})")
    r = node_q.shape[1]
    keys = (frames[:, None, None] * table.n_nodes + node_q[None]).ravel()  # (frame, query, searched node)
    sub_count = table.count[keys]
    per_q = sub_count.reshape(-1, r).sum(1)  # candidates of each (frame, query)
    keep = np.flatnonzero(per_q >= 2)
    if not len(keep):
        return empty
    per_q = per_q[keep]
    seg = np.concatenate([[0], np.cumsum(per_q)[:-1]])  # each (frame, query)'s first pair
    sub = (keep[:, None] * r + np.arange(r)).ravel()  # its searched nodes' blocks, one after the other
    sub_count = sub_count[sub]
    sub_seg = np.concatenate([[0], np.cumsum(sub_count)[:-1]])
    total = int(per_q.sum())
    qi = np.repeat(keep % nq, per_q)
    pos = np.repeat(table.start[keys[sub]] - sub_seg, sub_count) + np.arange(total)  # the pairs' places in the table
    distinct, which = np.unique(frames, return_inverse=True)
    cols, base = table.columns(distinct)  # only these frames' descriptors, gathered once
    k = which[keep // nq]
    local = pos + np.repeat(base[k] - table.offsets[distinct[k]], per_q)
    # 64-bit words as contiguous columns: four 1-D gathers are several times faster than one of rows
    a = np.ascontiguousarray(np.ascontiguousarray(desc_q).view(np.uint64).T)
    dist = np.bitwise_count(a[0][qi] ^ cols[0][local]).astype(np.int32)
    for w in range(1, 4):
        dist += np.bitwise_count(a[w][qi] ^ cols[w][local])
    best = np.minimum.reduceat(dist, seg)
    first = np.flatnonzero(dist == np.repeat(best, per_q))
    group = np.searchsorted(seg, first, side="right")
    first = first[np.concatenate([[True], group[1:] != group[:-1]])]  # the first minimum of each (frame, query)
    masked = dist.copy()
    masked[first] = np.iinfo(np.int32).max
    ok = best < ratio * np.minimum.reduceat(masked, seg)
    frame_i = keep[ok] // nq
    pairs = np.stack([keep[ok] % nq, table.order[pos[first][ok]] - table.offsets[frames[frame_i]]], 1)
    return [pairs[frame_i == k] for k in range(len(frames))]


def projection_matches(uv_q: np.ndarray, desc_q: np.ndarray | None, uv_p: np.ndarray, desc_p: np.ndarray,
                       radius: float, max_hamming: int) -> np.ndarray:
    """(M, 2) (query keypoint, projected point) matches, one to one: each point projected into the query at
    ``uv_p`` (P, 2) takes the query keypoint within ``radius`` pixels whose descriptor is nearest its own
    ``desc_p`` (P, 32) uint8, if at most ``max_hamming`` bits away, and each query keypoint keeps only its nearest
    such point (ties to the lower index, both times). ORB-SLAM's search by projection (``SearchByProjection``):
    once a pose is known the matches are looked for where the points must be, not by the ratio test over the whole
    image, which refuses a keypoint whose second-best match is near. The query's keypoints in a grid of cells
    ``radius`` wide, each point compared with those of the 3 x 3 cells around its own, all points in one
    vectorised pass (1-D columns throughout: a gather of (K, 2) rows and its row sums cost several times more)."""
    uv_q, uv_p = np.asarray(uv_q, np.float64).reshape(-1, 2), np.asarray(uv_p, np.float64).reshape(-1, 2)
    none = np.zeros((0, 2), np.int64)
    if desc_q is None or not len(uv_q) or not len(uv_p):
        return none
    if not radius > 0:
        raise ValueError(f"projection_matches: radius must be > 0, got {radius}")
    for name, d, n in (("query", desc_q, len(uv_q)), ("point", desc_p, len(uv_p))):
        if np.asarray(d).dtype != np.uint8 or np.shape(d) != (n, 32):
            raise ValueError(f"projection_matches: {n} {name} descriptors must be ({n}, 32) uint8, got "
                             f"{np.asarray(d).dtype} {np.shape(d)}")
    # the grid spans the keypoints (two empty cells on every side); a point beyond is put in the border cells,
    # where the distance test refuses it, so the points' spread does not size the grid
    lo = uv_q.min(0)
    cq = np.floor((uv_q - lo) / radius).astype(np.int64)
    top = cq.max(0)
    cp = np.clip(np.floor((uv_p - lo) / radius), -1, top + 1).astype(np.int64) + 2
    cq += 2
    gw, gh = int(top[0]) + 5, int(top[1]) + 5
    key = cq[:, 0] * gh + cq[:, 1]
    order = np.argsort(key, kind="stable")
    count = np.bincount(key, minlength=gw * gh)
    start = np.cumsum(count) - count
    cells = ((cp[:, 0] * gh + cp[:, 1])[:, None] + (np.arange(-1, 2)[:, None] * gh + np.arange(-1, 2)).ravel()).ravel()
    per = count[cells]
    total = int(per.sum())
    if not total:
        return none
    seg = np.cumsum(per) - per
    pi = np.repeat(np.arange(len(uv_p)), per.reshape(-1, 9).sum(1))
    at = np.repeat(start[cells] - seg, per) + np.arange(total)  # places among the keypoints sorted by cell
    xy_q = np.ascontiguousarray(uv_q[order].T, np.float32)  # float32: half the memory traffic of the widest pass
    xy_p = np.ascontiguousarray(uv_p.T, np.float32)
    dx, dy = xy_q[0][at] - xy_p[0][pi], xy_q[1][at] - xy_p[1][pi]
    near = np.flatnonzero(dx * dx + dy * dy <= np.float32(radius * radius))
    pi, at = pi[near], at[near]
    a = np.ascontiguousarray(np.ascontiguousarray(desc_q).view(np.uint64)[order].T)
    b = np.ascontiguousarray(np.ascontiguousarray(desc_p).view(np.uint64).T)
    dist = np.bitwise_count(a[0][at] ^ b[0][pi]).astype(np.int64)
    for w in range(1, 4):
        dist += np.bitwise_count(a[w][at] ^ b[w][pi])
    qi = order[at]
    good = np.flatnonzero(dist <= max_hamming)
    pi, qi, dist = pi[good], qi[good], dist[good]
    if not len(pi):
        return none
    n = max(len(uv_q), len(uv_p))
    o = _first_of_each(pi, dist * n + qi)  # each point its nearest keypoint
    pi, qi, dist = pi[o], qi[o], dist[o]
    o = _first_of_each(qi, dist * n + pi)  # then each keypoint its nearest point
    return np.stack([qi[o], pi[o]], 1)


def _first_of_each(group: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Indices of the smallest ``rank`` (unique within a group) of each value of ``group``; ``rank`` < 2**40."""
    o = np.argsort(group * (1 << 40) + rank)
    return o[np.concatenate([[True], group[o][1:] != group[o][:-1]])]
