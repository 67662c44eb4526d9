"""Geometry after retrieval: the query's camera by PnP against database frames' 3-D points (an extra variant).

Not the paper's method, and named as such (``refine='pnp'``, the rows "..., PnP on database depth" and "..., PnP on
triangulated points"). The paper regresses the relative pose with its head; here

1. the database keeps, per frame, its ORB keypoints (``inference.features``), their words in a vocabulary of its
   own (``inference.vocabulary``) and, where a keypoint has one, its world point: lifted with the frame's depth,
   ``X = R d K_c^-1 x + t`` (the depth read where the colour pixel's ray meets the depth image: 7-Scenes' colour
   and depth cameras differ, ``Scene.color_camera``), or triangulated from the frames' poses where a frame has
   no depth (``inference.triangulation``);
2. a query's ``candidates`` best frames by the bag of words are matched with it (Lowe's ratio test) and every
   match with a point enters one RANSAC PnP (``cv2.solvePnPRansac``, AP3P minimal sets, Levenberg-Marquardt on the
   inliers);
3. with that pose, the ``candidates`` database frames nearest to it by pose (the ground-truth neighbour score
   t / 0.1 m + r / 10 deg) are matched and solved again (the pose graph widens retrieval to the frames that see
   what the query sees), and the second pose is kept where it has the inliers;
4. under ``min_inliers`` inliers the pose stays the head's: the variant falls back to the paper's answer where
   geometry has nothing to say. ``Pose.inliers`` is the trust signal.

Why: on frames the recipe was not tuned on the head's relative pose does not improve its neighbour, while the
frames that see the same surfaces put the query within centimetres; the paper's descriptor does not find those
frames where the database lacks the query's own viewpoint, a bag of binary words does (docs/results.md,
"Retrieval for geometry"; every setting there chosen on fold a of the development recording).
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Sequence

import cv2
import numpy as np
from tqdm import tqdm

from distillpose_jax.data.sevenscenes import MAX_TRANSLATION_M, Frame, Intrinsics, checked_color, load_depth
from distillpose_jax.data.viewing import subject_distance
from distillpose_jax.inference import features, triangulation
from distillpose_jax.inference.features import keypoints, ratio_matches
from distillpose_jax.errors import LocalizeError
from distillpose_jax.inference.vocabulary import BowIndex, Vocabulary

# What a database's geometry block holds; recorded in it and checked on load (older blocks: rebuild).
FORMAT = f"{features.FEATURES}/bow-v2"
REPROJECTION_PX = 8.0  # RANSAC threshold at 640 px wide, scaled with the query's width
ITERATIONS = 1000
ASPECT_TOLERANCE = 0.01  # a query's width / height against its camera's
# Per frame, where its points came from (``GeometryIndex.sources``).
NONE, DEPTH, TRIANGULATED = 0, 1, 2
MIN_POINTS = 30  # a frame with fewer points is counted as too few for PnP in the build report
SENSOR_ANGLE = 180  # the ``angles`` entry of a point lifted with depth: no triangulation angle limits it
# (candidates, min_inliers) by the database's points. Triangulated frames hold about half the points, and less
# certain ones (a median 806 a frame on fold a against 1,496 with depth): more frames at once and a lower bar. Chosen on
# fold a without depth at --gap 30 (within 10 cm / 10 deg): (3, 30) 61 %, (4, 20) 68 %, (5, 20) 69 %, (6, 20)
# 71 %, (5, 30) 65 %; without the gap 84 % for (3, 30) and (5, 20); the fewest candidates within 2 points of the
# best, as each costs about 4 ms a query (docs/results.md, "Without depth").
BY_POINTS = {"database depth": (3, 30), "triangulated": (5, 20)}


@dataclasses.dataclass(frozen=True)
class PnPSettings:
    """The geometric path's settings, in one place (each chosen on fold a, docs/results.md).

    ``retrieval``: ``"bow"`` (the database's bag of words) or ``"descriptor"`` (the model's nearest neighbours, the
    row before the bag of words); ``candidates``: frames matched at once; ``second_pass``: match again the frames
    nearest the first pose; ``min_inliers``: under this the head's pose is kept; ``candidates`` and
    ``min_inliers`` left None follow the database's points (``BY_POINTS``, ``for_points``); ``query_features``:
    the query's ORB keypoints (the database keeps 2,000 a frame): on fold a 1,000 took 18 / 16 ms a query against
    24 / 23 ms for 2,000, at 89 / 97 % within 10 cm / 10 deg against 95 / 97 % (with and without the gap);
    ``min_angle_deg``: each solve first uses only the points whose rays meet at least this wide (triangulated
    points from narrow rays are the least certain in depth), all of them where those give under ``min_inliers``
    (0: all at once)."""

    retrieval: str = "bow"
    candidates: int | None = None
    second_pass: bool = True
    min_inliers: int | None = None
    query_features: int = features.N_FEATURES
    min_angle_deg: int = 12

    def check(self) -> "PnPSettings":
        if self.retrieval not in ("bow", "descriptor"):
            raise LocalizeError(f"PnP retrieval must be 'bow' or 'descriptor', got {self.retrieval!r}")
        for name in ("candidates", "min_inliers", "query_features"):
            v = getattr(self, name)
            if v is None and name != "query_features":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise LocalizeError(f"PnP {name} must be an integer >= 1, got {v!r}")
        v = self.min_angle_deg
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= SENSOR_ANGLE:
            raise LocalizeError(f"PnP min_angle_deg must be an integer in [0, {SENSOR_ANGLE}], got {v!r}")
        return self

    def for_points(self, point_kind: str) -> "PnPSettings":
        """These settings with ``candidates`` and ``min_inliers`` left None set for a database whose points are
        ``point_kind`` (``GeometryIndex.point_kind``): sensor depth, or any triangulated points."""
        candidates, min_inliers = BY_POINTS["database depth" if point_kind == "database depth" else "triangulated"]
        return dataclasses.replace(self, candidates=candidates if self.candidates is None else self.candidates,
                                   min_inliers=min_inliers if self.min_inliers is None else self.min_inliers)


@dataclasses.dataclass
class GeometryIndex:
    """Per database frame i: the ORB descriptors ``descriptors[offsets[i]:offsets[i+1]]`` (uint8, 32 bytes) of
    all its keypoints, their vocabulary ``words``, whether each has a world point (``valid``) and, where it has,
    the point (``points``, float32, the poses' units; zeros elsewhere); ``sources[i]`` says where frame i's points
    came from (NONE, DEPTH, TRIANGULATED); ``angles`` (uint8) the widest angle in degrees between two rays of each
    triangulated point (``SENSOR_ANGLE`` for one lifted with depth, 0 without a point). All keypoints are matched, so that Lowe's ratio test sees the whole
    image; only those with points enter PnP. ``intrinsics``: the camera the queries are assumed to have (the
    scene's colour camera), at its own resolution."""

    offsets: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    intrinsics: Intrinsics
    words: np.ndarray
    vocabulary: Vocabulary
    sources: np.ndarray
    angles: np.ndarray
    format: str = FORMAT
    _bow: BowIndex | None = dataclasses.field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Frame i's descriptors, points, valid and angles."""
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return self.descriptors[a:b], self.points[a:b], self.valid[a:b], self.angles[a:b]

    @property
    def bow(self) -> BowIndex:
        if self._bow is None:
            self._bow = BowIndex.build(self.words, self.offsets, self.vocabulary.n_words)
        return self._bow

    def points_per_frame(self) -> np.ndarray:
        return np.add.reduceat(np.append(self.valid, False).astype(np.int64), self.offsets[:-1])[: len(self)] * (
            np.diff(self.offsets) > 0)

    @property
    def point_kind(self) -> str:
        """What the 3-D points are: 'database depth', 'triangulated points', 'depth and triangulated points', or
        'none' (the name of the PnP row)."""
        kinds = {int(s) for s in np.unique(self.sources)} - {NONE}
        if not self.valid.any() or not kinds:
            return "none"
        return {frozenset({DEPTH}): "database depth", frozenset({TRIANGULATED}): "triangulated points"}.get(
            frozenset(kinds), "depth and triangulated points")

    def report(self) -> str:
        """One line: frames, keypoints, points per frame and where from; says plainly when there are too few."""
        per = self.points_per_frame()
        n_src = {name: int(np.sum(self.sources == code)) for name, code in (("depth", DEPTH), ("triangulated", TRIANGULATED))}
        line = (f"geometry: {len(self)} frames, {len(self.descriptors)} ORB keypoints, {int(self.valid.sum())} with 3-D "
                f"points (median {int(np.median(per)) if len(per) else 0} a frame; {n_src['depth']} frames from depth, "
                f"{n_src['triangulated']} triangulated)")
        few = int(np.sum(per < MIN_POINTS))
        if self.point_kind == "none":
            line += "; no 3-D points at all: PnP cannot localize against this database"
        elif few:
            line += f"; {few} frames have fewer than {MIN_POINTS} points, too few for PnP on their own"
        return line

    def to_arrays(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(meta, arrays) as a database file stores them (``Database.save`` prefixes the arrays' names with
        ``geometry_``); ``from_arrays`` reads them back."""
        meta = {"format": self.format, "intrinsics": list(dataclasses.astuple(self.intrinsics)),
                "branching": self.vocabulary.branching, "levels": len(self.vocabulary.centers)}
        arrays = {"offsets": self.offsets.astype(np.int64), "descriptors": self.descriptors,
                  "points": self.points.astype(np.float32), "valid": self.valid, "words": self.words.astype(np.int32),
                  "sources": self.sources.astype(np.uint8), "angles": self.angles.astype(np.uint8)}
        return meta, arrays | {f"vocabulary_{i}": c for i, c in enumerate(self.vocabulary.centers)}

    @classmethod
    def from_arrays(cls, arrays: dict | None, meta, n: int, where: str) -> "GeometryIndex":
        """The geometry block of a database file of ``n`` frames (arrays without their ``geometry_`` prefix, and
        meta ``geometry``), checked (``check``); one line naming ``where``. Used by ``Database.load`` and by the
        ONNX Runtime script, which has no JAX."""
        if arrays is None or not isinstance(meta, dict) or not isinstance(meta.get("intrinsics"), list) or len(meta["intrinsics"]) != 6:
            raise LocalizeError(f"{where}: geometry arrays and meta 'geometry' (format, intrinsics) must come together")
        if meta.get("format") != FORMAT:
            raise LocalizeError(f"{where}: geometry format {meta.get('format', meta.get('features'))!r}, this version reads "
                                f"{FORMAT!r} (rebuild it with bin/build-db --geometry)")
        fx, fy, cx, cy, w, h = meta["intrinsics"]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0 for v in (fx, fy, cx, cy, w, h)):
            raise LocalizeError(f"{where}: geometry intrinsics must be 6 positive numbers, got {meta['intrinsics']!r}")
        k, levels = meta.get("branching"), meta.get("levels")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in (k, levels)):
            raise LocalizeError(f"{where}: geometry branching and levels must be positive integers, got {k!r}, {levels!r}")
        needed = ["offsets", "descriptors", "points", "valid", "words", "sources", "angles"] + [f"vocabulary_{i}" for i in range(levels)]
        missing = [f"geometry_{m}" for m in needed if m not in arrays]
        if missing:
            raise LocalizeError(f"{where}: geometry lacks {', '.join(missing)}")
        index = cls(arrays["offsets"], arrays["descriptors"], arrays["points"], arrays["valid"],
                    Intrinsics(float(fx), float(fy), float(cx), float(cy), int(w), int(h)), arrays["words"],
                    Vocabulary([arrays[f"vocabulary_{i}"] for i in range(levels)], k), arrays["sources"], arrays["angles"])
        index.check(n, where)
        return index

    def check(self, n: int, where: str) -> None:
        """Shapes, dtypes and ranges, with one line naming ``where`` (a file) and the problem."""
        o, d, p, v = self.offsets, self.descriptors, self.points, self.valid
        if self.format != FORMAT:
            raise LocalizeError(f"{where}: geometry format {self.format!r}, this version reads {FORMAT!r} "
                                "(rebuild it with bin/build-db --geometry)")
        if o.dtype.kind not in "iu" or o.shape != (n + 1,) or o[0] != 0 or np.any(np.diff(o) < 0) or o[-1] != len(d):
            raise LocalizeError(f"{where}: geometry offsets must be {n + 1} non-decreasing integers from 0 to the "
                                f"number of keypoints, got {o.dtype} {o.shape}")
        if d.dtype != np.uint8 or d.ndim != 2 or d.shape[1] != 32:
            raise LocalizeError(f"{where}: geometry descriptors must be uint8 (M, 32) ORB, got {d.dtype} {d.shape}")
        if p.dtype.kind != "f" or p.shape != (len(d), 3) or not np.all(np.isfinite(p)):
            raise LocalizeError(f"{where}: geometry points must be {len(d)} finite float (x, y, z), got {p.dtype} {p.shape}")
        if p.size and np.max(np.abs(p)) > MAX_TRANSLATION_M:
            raise LocalizeError(f"{where}: geometry points reach {np.max(np.abs(p)):.3g}, beyond {MAX_TRANSLATION_M:g} "
                                "(rebuild it with bin/build-db --geometry)")
        if v.dtype != np.bool_ or v.shape != (len(d),):
            raise LocalizeError(f"{where}: geometry valid must be {len(d)} booleans, got {v.dtype} {v.shape}")
        if np.any(v & np.all(p == 0, 1)):
            raise LocalizeError(f"{where}: geometry valid marks {int(np.sum(v & np.all(p == 0, 1)))} keypoints whose "
                                "points are unset (0, 0, 0)")
        self.vocabulary.check(where)
        w = self.words
        if w.dtype.kind not in "iu" or w.shape != (len(d),) or (w.size and (w.min() < 0 or w.max() >= self.vocabulary.n_words)):
            raise LocalizeError(f"{where}: geometry words must be {len(d)} integers in [0, {self.vocabulary.n_words}), "
                                f"got {w.dtype} {w.shape}")
        s = self.sources
        if s.dtype.kind not in "iu" or s.shape != (n,) or not np.all(np.isin(s, (NONE, DEPTH, TRIANGULATED))):
            raise LocalizeError(f"{where}: geometry sources must be {n} codes 0 / 1 / 2, got {s.dtype} {s.shape}")
        a = self.angles
        if a.dtype != np.uint8 or a.shape != (len(d),) or (a.size and a.max() > SENSOR_ANGLE):
            raise LocalizeError(f"{where}: geometry angles must be {len(d)} uint8 degrees in [0, {SENSOR_ANGLE}], "
                                f"got {a.dtype} {a.shape}")


def lift(uv: np.ndarray, depth: np.ndarray, color: Intrinsics, depth_camera: Intrinsics, pose: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray]:
    """World points of the keypoints ``uv`` (pixels of the colour image, camera ``color`` at its size) with valid
    depth: the ray ``x = K_c^-1 (u, v, 1)`` meets the depth image (camera ``depth_camera`` at the depth map's size;
    one optical centre assumed, as 7-Scenes is used) at ``K_d x``; ``X = R d x + t``. Returns (mask, points)."""
    h, w = depth.shape
    kd = depth_camera.scaled(w, h)
    x = (uv[:, 0] - color.cx) / color.fx
    y = (uv[:, 1] - color.cy) / color.fy
    px = np.clip(np.round(np.stack([kd.fx * x + kd.cx, kd.fy * y + kd.cy], 1)).astype(int), 0, [w - 1, h - 1])
    d = depth[px[:, 1], px[:, 0]]
    ok = d > 0
    x_cam = np.stack([x[ok] * d[ok], y[ok] * d[ok], d[ok]], 1)
    return ok, (x_cam @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)


def build_geometry(frames: Sequence[Frame], color_camera: Intrinsics, depth_camera: Intrinsics | None = None,
                   use_depth: bool = True, progress: bool = True) -> GeometryIndex:
    """The database side: ORB keypoints of every frame's colour image at full resolution; points lifted with its
    depth where it has depth (and ``use_depth``: a sparse model's depth is too sparse for keypoints to land on),
    triangulated from the poses of all frames for those without; a vocabulary of the database's descriptors.
    ``color_camera``: the scene's colour camera (a frame's own camera overrides it, as colour and depth camera);
    ``depth_camera``: the scene's depth camera (default the colour camera: registered depth)."""
    depth_camera = depth_camera or color_camera
    uvs, descs, cams, pts, valid, sources, angles = [], [], [], [], [], [], []
    sizes = {f.scene: (color_camera.height, color_camera.width) for f in frames}
    for f in tqdm(frames, desc="database geometry: ORB keypoints", unit="frame", disable=not progress, file=sys.stderr):
        img = checked_color(f, sizes)  # a colour image of another size than its camera: refused, naming the file
        uv, desc = keypoints(img)
        desc = desc if desc is not None else np.zeros((0, 32), np.uint8)
        h, w = img.shape[:2]
        cam = (f.intrinsics or color_camera).scaled(w, h)
        ok, full = np.zeros(len(uv), bool), np.zeros((len(uv), 3), np.float32)
        if use_depth and f.depth_path is not None and len(uv):
            depth, dcam = load_depth(f.depth_path), f.intrinsics or depth_camera
            if depth.shape != (dcam.height, dcam.width):
                raise LocalizeError(f"{f.depth_path}: depth is {depth.shape[1]}x{depth.shape[0]}, its camera says "
                                    f"{dcam.width}x{dcam.height}")
            ok, world = lift(uv, depth, cam, dcam, f.pose)
            full[ok] = world
        uvs.append(uv), descs.append(desc), cams.append(cam), pts.append(full), valid.append(ok)
        angles.append(np.where(ok, SENSOR_ANGLE, 0).astype(np.uint8))
        sources.append(DEPTH if ok.any() else NONE)
    missing = [i for i, f in enumerate(frames) if not (use_depth and f.depth_path is not None)]
    if missing and len(frames) >= 2:
        poses = np.stack([f.pose for f in frames])
        triangulated = triangulation.triangulate(uvs, descs, poses, cams, _scene_scale(poses, pts, valid), progress)
        for i in missing:
            valid[i], pts[i], angles[i] = triangulated[i]
            sources[i] = TRIANGULATED if valid[i].any() else NONE
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in uvs])]).astype(np.int64)
    all_desc = np.concatenate(descs)
    vocab = Vocabulary.train(all_desc) if len(all_desc) else Vocabulary.empty()  # no keypoints: an index of nothing
    return GeometryIndex(offsets, all_desc, np.concatenate(pts), np.concatenate(valid), color_camera,
                         vocab.words(all_desc), vocab, np.asarray(sources, np.uint8), np.concatenate(angles))


def _scene_scale(poses: np.ndarray, pts: list[np.ndarray], valid: list[np.ndarray]) -> float:
    """The camera-to-subject distance: the median depth of the points lifted so far, else where the optical
    axes meet (``data.viewing``), else the cameras' spread (every camera looks the same way)."""
    depths = [np.linalg.norm(p[v] - pose[:3, 3], axis=1) for p, v, pose in zip(pts, valid, poses) if v.any()]
    if depths:
        return float(np.median(np.concatenate(depths)))
    scale = subject_distance(poses)
    if scale is None:
        scale = float(np.median(np.linalg.norm(poses[:, :3, 3] - np.median(poses[:, :3, 3], 0), axis=1)))
    return scale if np.isfinite(scale) and scale > 0 else 1.0


def quaternion_of_rotation_vector(rvec: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w >= 0, of the rotation by |rvec| about rvec (numpy: one query at a time, no device call)."""
    theta = float(np.linalg.norm(rvec))
    axis = rvec / theta if theta > 0 else np.zeros(3)
    q = np.concatenate([[np.cos(theta / 2)], np.sin(theta / 2) * axis])
    return q if q[0] >= 0 else -q


def pose_from_points(world: np.ndarray, pixels: np.ndarray, K: np.ndarray, reprojection_px: float = REPROJECTION_PX
                     ) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q): the camera-to-world pose of a camera seeing the world points (M, 3) at ``pixels`` (M, 2)
    by RANSAC PnP (AP3P minimal sets, then Levenberg-Marquardt on the inliers), or (0, None, None). AP3P, not
    EPnP: on fold a the same share within 10 cm / 10 deg (95 / 97 % against 94 / 100 % with and without the gap)
    in 75 % of the time."""
    if len(world) < 6:
        return 0, None, None
    obj, img = np.asarray(world, np.float64), np.asarray(pixels, np.float64)
    found, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=ITERATIONS,
                                                reprojectionError=reprojection_px, flags=cv2.SOLVEPNP_AP3P)
    if not found or inl is None or len(inl) < 6:
        return 0, None, None
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl[:, 0]], img[inl[:, 0]], K, None, rvec, tvec)
    r_wc = cv2.Rodrigues(rvec)[0]  # world -> camera; the pose is its inverse
    t = -r_wc.T @ tvec[:, 0]
    q = quaternion_of_rotation_vector(-rvec[:, 0])  # camera -> world: the inverse rotation
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        return 0, None, None
    return len(inl), t, q


def solve_pnp(uv_q: np.ndarray, desc_q, index: GeometryIndex, frames: Sequence[int], K: np.ndarray,
              reprojection_px: float = REPROJECTION_PX, words_q=None, cache=None, min_angle_deg: int = 0,
              min_inliers: int = 1) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(inliers, t, q) of the query's camera-to-world pose from its matches to the given database frames'
    keypoints with points, all in one PnP; (0, None, None) where PnP finds no pose. With the query's vocabulary
    ``words_q`` a query descriptor meets only the frame's descriptors of its own first-level node
    (``features.node_matches``): on fold a 95 / 97 % within 10 cm / 10 deg (with and without the gap) against
    90 / 98 % for all against all (``ratio_matches``), in a third of the time; finer nodes lost matches (88 / 95 %
    at 256). ``cache``: a dict of frames already matched with this query. With ``min_angle_deg`` the points whose
    rays meet at least that wide are solved first, and all of them only where those give under ``min_inliers``:
    on fold a without depth 58 / 66 % within 10 cm / 10 deg (with and without the gap) for 12 deg alone, 45 / 78 %
    for all points, and for the two in turn the figures in docs/results.md."""
    world, pixels, angles = [], [], []
    for j in frames:
        if cache is not None and int(j) in cache:
            w, px, ang = cache[int(j)]
        else:
            d, p, v, ang = index.frame(int(j))
            if words_q is None:
                m = ratio_matches(desc_q, d)
            else:  # within the vocabulary's first-level nodes (64), as ORB-SLAM matches within DBoW2's nodes
                a, per_node = int(index.offsets[int(j)]), index.vocabulary.n_words // index.vocabulary.branching
                m = features.node_matches(desc_q, words_q // per_node, d, index.words[a:a + len(d)] // per_node)
            m = m[v[m[:, 1]]] if len(m) else m
            w, px, ang = p[m[:, 1]], uv_q[m[:, 0]], ang[m[:, 1]]
            if cache is not None:
                cache[int(j)] = (w, px, ang)
        world.append(w)
        pixels.append(px)
        angles.append(ang)
    if not world:
        return 0, None, None
    world, pixels, angles = np.concatenate(world), np.concatenate(pixels), np.concatenate(angles)
    wide = angles >= min_angle_deg
    if not wide.all():
        found = pose_from_points(world[wide], pixels[wide], K, reprojection_px)
        if found[0] >= min_inliers:
            return found
    return pose_from_points(world, pixels, K, reprojection_px)


def nearest_by_pose(t: np.ndarray, q: np.ndarray, db_t: np.ndarray, db_q: np.ndarray, k: int) -> np.ndarray:
    """The k database entries nearest to the pose (t, q) by t / 0.1 m + r / 10 deg."""
    cos = np.clip(np.abs(np.asarray(db_q, np.float64) @ np.asarray(q, np.float64)), 0.0, 1.0)
    score = np.linalg.norm(db_t - t, axis=1) / 0.1 + np.degrees(2.0 * np.arccos(cos)) / 10.0
    return np.argsort(score, kind="stable")[:k]


def query_camera(image_shape, camera: Intrinsics, i: int) -> Intrinsics:
    """``camera`` scaled to the query's size; a query whose aspect is not the camera's (a crop, a rotated photo)
    is refused: scaling would solve it with a stretched camera."""
    h, w = image_shape[:2]
    if abs((w / h) / (camera.width / camera.height) - 1.0) > ASPECT_TOLERANCE:
        raise LocalizeError(f"query {i}: image {w}x{h} does not have its camera's aspect ({camera.width}x{camera.height}): "
                            "give the query its own intrinsics (a crop or a rotated photo is another camera)")
    return camera.scaled(w, h)


def refine(images, t: np.ndarray, q: np.ndarray, index: GeometryIndex, db_t: np.ndarray, db_q: np.ndarray,
           candidates: np.ndarray | None = None, intrinsics=None, settings: PnPSettings = PnPSettings()):
    """For each query image (a stack (B, H, W, 3) or a list of B images of any size; None: a row not to refine,
    e.g. a batch's padding): PnP against its retrieved frames (the bag of words', or ``candidates`` (B, k) where
    ``settings.retrieval`` is 'descriptor'), then against the frames nearest that pose; where the pose has at
    least ``settings.min_inliers`` inliers, (t, q) is replaced (settings left None follow the database's points,
    ``PnPSettings.for_points``). ``intrinsics``: the queries' camera (one
    ``Intrinsics``, or one per query; None = the database's), scaled to each image's size. ``db_t``, ``db_q``:
    the database frames' poses. Returns (t, q, inliers (B,))."""
    settings = settings.check().for_points(index.point_kind)
    if index.point_kind == "none":
        raise LocalizeError("the database's geometry has no 3-D points (no depth, and too few frames seeing the same "
                            "surfaces to triangulate): PnP cannot localize against it")
    t, q = np.array(t, np.float64), np.array(q, np.float64)
    inliers = np.zeros(len(t), np.int64)
    per_query = intrinsics if isinstance(intrinsics, (list, tuple)) else [intrinsics] * len(t)
    if len(per_query) != len(t):
        raise LocalizeError(f"{len(per_query)} query intrinsics for {len(t)} queries")
    k = min(settings.candidates, len(index))
    for i, img in enumerate(images):
        if img is None:
            continue
        cam = query_camera(np.shape(img), per_query[i] or index.intrinsics, i)
        px = REPROJECTION_PX * cam.width / 640.0
        uv, desc = keypoints(img, settings.query_features)
        if desc is None or len(uv) < 6:
            continue
        words = index.vocabulary.words(desc)
        if settings.retrieval == "bow":
            first = np.argsort(-index.bow.scores(words), kind="stable")[:k]
        else:
            if candidates is None:
                raise LocalizeError("PnP retrieval 'descriptor' needs the model's candidates")
            first = np.asarray(candidates[i]).reshape(-1)[:k]
        cache = {}
        solve = lambda frames: solve_pnp(uv, desc, index, frames, cam.K, px, words, cache,  # noqa: E731
                                         settings.min_angle_deg, settings.min_inliers)
        best = solve(first)
        if settings.second_pass and best[0] >= settings.min_inliers:
            near = nearest_by_pose(best[1], best[2], db_t, db_q, k)
            if set(near.tolist()) != set(first.tolist()):
                again = solve(near)
                if again[0] >= settings.min_inliers:
                    best = again
        inliers[i] = best[0]
        if best[0] >= settings.min_inliers:
            t[i], q[i] = best[1], best[2]
    return t.astype(np.float32), q.astype(np.float32), inliers
