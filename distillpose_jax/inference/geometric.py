"""Geometry after retrieval: ORB matches against the retrieved neighbours' depth, then PnP (an extra variant).

Not the paper's method, and clearly named as such (``refine='pnp'``, the row "..., PnP on database depth"). The
paper regresses the relative pose with its head; here the retrieved neighbours' keypoints are lifted to 3-D with
their depth and pose, by the frustum-overlap back-projection ``X = R_db d K^-1 x + t_db``, and the query's
camera is solved by RANSAC PnP on the query's matches to them (``cv2.solvePnPRansac``, EPnP minimal sets, then
Levenberg-Marquardt on the inliers). The neighbour with the most inliers wins; with fewer than ``min_inliers``
inliers the pose stays the head's, so the variant falls back to the paper's answer wherever geometry has
nothing to say (no texture, no depth, a neighbour that sees another part of the scene).

Why: on frames the recipe was not tuned on, the head's relative pose does not improve its neighbour (it has
memorised the training frames' poses), while the neighbour itself is usually a frame that sees the same
surfaces. Settings (ORB 2,000 keypoints, the scene's intrinsics for the query, 3 neighbours, 30 inliers) were
chosen on fold a of the development recording and reported on folds b, c, d (docs/results.md, "Geometry after
retrieval"). The inlier count is returned with each pose (``Pose.inliers``): a direct measure of how far the
pose can be trusted.

The database side (``build_geometry``) keeps, for each database frame, the ORB descriptors of its keypoints
with valid depth and their world points; frames without depth simply have none.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Sequence

import cv2
import numpy as np
from tqdm import tqdm

from distillpose_jax import geometry
from distillpose_jax.data.sevenscenes import Frame, Intrinsics, load_color, load_depth
from distillpose_jax.inference.model import LocalizeError

FEATURES = "orb-2000"  # the one feature set; recorded in the database and checked on load
N_FEATURES = 2000
RATIO = 0.8  # Lowe's ratio test
REPROJECTION_PX = 8.0  # RANSAC threshold at 640x480, scaled with the query's width
ITERATIONS = 1000
DEFAULT_CANDIDATES = 3
DEFAULT_MIN_INLIERS = 30


@dataclasses.dataclass
class GeometryIndex:
    """Per database frame i: ORB descriptors ``descriptors[offsets[i]:offsets[i+1]]`` (uint8, 32 bytes) of all
    its keypoints, whether each has valid depth (``valid``) and, where it has, its world point (``points``,
    float32, metres; zeros elsewhere). All keypoints are matched, so that Lowe's ratio test sees the whole image;
    only those with depth enter PnP. ``intrinsics``: the camera the queries are assumed to have (the scene's),
    at its own resolution."""

    offsets: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    intrinsics: Intrinsics
    features: str = FEATURES

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.descriptors[a:b], self.points[a:b], self.valid[a:b]

    def check(self, n: int, where: str) -> None:
        """Shapes, dtypes and ranges, with one line naming ``where`` (a file) and the problem."""
        o, d, p = self.offsets, self.descriptors, self.points
        if self.features != FEATURES:
            raise LocalizeError(f"{where}: geometry features {self.features!r}, this version reads {FEATURES!r}")
        if o.dtype.kind not in "iu" or o.shape != (n + 1,) or o[0] != 0 or np.any(np.diff(o) < 0) or o[-1] != len(d):
            raise LocalizeError(f"{where}: geometry offsets must be {n + 1} non-decreasing integers from 0 to the "
                                f"number of keypoints, got {o.dtype} {o.shape}")
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
            raise LocalizeError(f"{where}: geometry descriptors must be uint8 (M, 32) ORB, got {d.dtype} {d.shape}")
        if p.dtype.kind != "f" or p.shape != (len(d), 3) or not np.all(np.isfinite(p)):
            raise LocalizeError(f"{where}: geometry points must be {len(d)} finite float (x, y, z), got {p.dtype} {p.shape}")
        if self.valid.dtype != np.bool_ or self.valid.shape != (len(d),):
            raise LocalizeError(f"{where}: geometry valid must be {len(d)} booleans, got {self.valid.dtype} {self.valid.shape}")


def _orb():
    return cv2.ORB_create(N_FEATURES)


def keypoints(image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """ORB keypoints (M, 2) in pixels and descriptors (M, 32) uint8 (None where the image has none)."""
    img = np.asarray(image_rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise LocalizeError(f"PnP needs uint8 RGB images (H, W, 3), got {img.dtype} {img.shape}")
    kps, desc = _orb().detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
    return np.array([k.pt for k in kps], np.float32).reshape(-1, 2), desc


def lift(uv: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of the keypoints ``uv`` (colour pixels) with valid depth: ``X = R d K^-1 x + t`` (the
    depth pixel under the keypoint; 7-Scenes' colour and depth are not registered, and are used as if they were,
    as the frustum overlap does). Returns (mask of keypoints kept, points (M', 3))."""
    h, w = depth.shape
    k = intrinsics.scaled(w, h)
    px = np.clip(np.round(uv).astype(int), 0, [w - 1, h - 1])
    d = depth[px[:, 1], px[:, 0]]
    ok = d > 0
    x_cam = np.stack([(uv[ok, 0] - k.cx) / k.fx * d[ok], (uv[ok, 1] - k.cy) / k.fy * d[ok], d[ok]], 1)
    return ok, (x_cam @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)


def build_geometry(frames: Sequence[Frame], intrinsics: Intrinsics, progress: bool = True) -> GeometryIndex:
    """The database side: ORB keypoints of every frame's colour image, lifted with its depth (none without)."""
    offsets, descs, points, valid = [0], [], [], []
    for f in tqdm(frames, desc="database geometry", unit="frame", disable=not progress, file=sys.stderr):
        n = 0
        if f.depth_path is not None:
            uv, desc = keypoints(load_color(f.color_path))
            if desc is not None and len(uv):
                ok, pts = lift(uv, load_depth(f.depth_path), f.intrinsics or intrinsics, f.pose)
                full = np.zeros((len(uv), 3), np.float32)
                full[ok] = pts
                descs.append(desc)
                points.append(full)
                valid.append(ok)
                n = len(uv)
        offsets.append(offsets[-1] + n)
    return GeometryIndex(np.asarray(offsets, np.int64),
                         np.concatenate(descs) if descs else np.zeros((0, 32), np.uint8),
                         np.concatenate(points) if points else np.zeros((0, 3), np.float32),
                         np.concatenate(valid) if valid else np.zeros(0, bool), intrinsics)


def _matches(desc_q: np.ndarray, desc_db: np.ndarray) -> np.ndarray:
    """(M, 2) (query, database) keypoint indices passing the ratio test."""
    if desc_q is None or len(desc_q) < 2 or len(desc_db) < 2:
        return np.zeros((0, 2), int)
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc_q, desc_db, k=2)
    out = [(m.queryIdx, m.trainIdx) for m, n in (p for p in pairs if len(p) == 2) if m.distance < RATIO * n.distance]
    return np.array(out, int).reshape(-1, 2)


def pose_from_points(world: np.ndarray, pixels: np.ndarray, K: np.ndarray, reprojection_px: float = REPROJECTION_PX
                     ) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q): the camera-to-world pose of a camera seeing the world points (M, 3) at ``pixels`` (M, 2)
    by RANSAC PnP (EPnP minimal sets, then Levenberg-Marquardt on the inliers), or (0, None, None)."""
    if len(world) < 6:
        return 0, None, None
    obj, img = np.asarray(world, np.float64), np.asarray(pixels, np.float64)
    found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=ITERATIONS,
                                                reprojectionError=reprojection_px, flags=cv2.SOLVEPNP_EPNP)
    if not found or inl is None or len(inl) < 6:
        return 0, None, None
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl[:, 0]], img[inl[:, 0]], K, None, rvec, tvec)
    r_wc = cv2.Rodrigues(rvec)[0]  # world -> camera; the pose is its inverse
    t = -r_wc.T @ tvec[:, 0]
    q = np.asarray(geometry.quat_canonical(geometry.rotmat_to_quat(r_wc.T)))
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        return 0, None, None
    return len(inl), t, q


def solve_pnp(uv_q: np.ndarray, desc_q, desc_db: np.ndarray, points_db: np.ndarray, valid_db: np.ndarray,
              K: np.ndarray, reprojection_px: float = REPROJECTION_PX) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q) of the query's camera-to-world pose from its matches to one frame's keypoints (those
    with depth), or (0, None, None) where PnP finds no pose."""
    m = _matches(desc_q, desc_db)
    m = m[valid_db[m[:, 1]]] if len(m) else m
    return pose_from_points(points_db[m[:, 1]], uv_q[m[:, 0]], K, reprojection_px)


def refine(images, candidates: np.ndarray, t: np.ndarray, q: np.ndarray, index: GeometryIndex,
           intrinsics=None, min_inliers: int = DEFAULT_MIN_INLIERS):
    """For each query image (a stack (B, H, W, 3) or a list of B images of any size; None: a row not to refine,
    e.g. a batch's padding) and its candidate database entries (B, k): PnP against each, the most inliers wins;
    where it has at least ``min_inliers``, (t, q) is replaced. ``intrinsics``: the queries' camera (one ``Intrinsics``, or one per query, None = the database's
    scene camera), scaled to each image's size. Returns (t, q, inliers (B,))."""
    t, q = np.array(t, np.float64), np.array(q, np.float64)
    inliers = np.zeros(len(t), np.int64)
    per_query = intrinsics if isinstance(intrinsics, (list, tuple)) else [intrinsics] * len(t)
    if len(per_query) != len(t):
        raise LocalizeError(f"{len(per_query)} query intrinsics for {len(t)} queries")
    for i, img in enumerate(images):
        if img is None:
            continue
        h, w = np.shape(img)[:2]
        cam = (per_query[i] or index.intrinsics).scaled(w, h)
        uv, desc = keypoints(img)
        best = (0, None, None)
        for j in np.asarray(candidates[i]).reshape(-1):
            cand = solve_pnp(uv, desc, *index.frame(int(j)), cam.K, REPROJECTION_PX * w / 640.0)
            if cand[0] > best[0]:
                best = cand
        inliers[i] = best[0]
        if best[0] >= min_inliers:
            t[i], q[i] = best[1], best[2]
    return t.astype(np.float32), q.astype(np.float32), inliers
