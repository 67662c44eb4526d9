"""The database side of the geometric path (``pnp.solve``): per frame its ORB keypoints, their words in
a vocabulary of the database's own, and a world point where a keypoint has one.

``build_geometry`` keeps every frame's ORB keypoints (``pnp.features``), their words
(``pnp.vocabulary``) and, where a keypoint has one, its world point: lifted with the frame's depth,
``X = R d K_c^-1 x + t`` (the depth read where the colour pixel's ray meets the depth image: 7-Scenes' colour and
depth cameras differ, ``Scene.color_camera``), or triangulated from the frames' poses where a frame has no depth
(``pnp.triangulation``). ``GeometryIndex`` holds them, checks them, and is stored in a database file
(``to_arrays`` / ``from_arrays``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import os
import sys
from typing import Sequence

import cv2
import numpy as np
from tqdm import tqdm

from distillpose_jax import row_names
from distillpose_jax.data.cameras import CaptureCamera, Intrinsics, intrinsics_from_dict
from distillpose_jax.data.sevenscenes import MAX_TRANSLATION_M, DatasetError, Frame, checked_color, load_depth
from distillpose_jax.data.viewing import subject_distance
from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.infra.npz import memory_mapped
from distillpose_jax.pnp import features, triangulation
from distillpose_jax.pnp.features import keypoints
from distillpose_jax.pnp.settings import SENSOR_ANGLE
from distillpose_jax.pnp.vocabulary import BowIndex, Vocabulary, levels_for

# What a database's geometry block holds; recorded in it and checked on load (older blocks: rebuild).
FORMAT = f"{features.FEATURES}/bow-v3"  # v3: the frames' map corrections
# Per frame, where its points came from (``GeometryIndex.sources``).
NONE, DEPTH, TRIANGULATED = 0, 1, 2
MIN_POINTS = 30  # a frame with fewer points is counted as too few for PnP in the build report
FILE_PREFIX = "geometry_"  # the block's arrays in a database file: geometry_offsets, geometry_points, ...


@dataclasses.dataclass
class GeometryIndex:
    """Per database frame i: the ORB descriptors ``descriptors[offsets[i]:offsets[i+1]]`` (uint8, 32 bytes) of
    all its keypoints, their vocabulary ``words``, whether each has a world point (``valid``) and, where it has,
    the point (``points``, float32, the poses' units; zeros elsewhere); ``sources[i]`` says where frame i's points
    came from (NONE, DEPTH, TRIANGULATED); ``angles`` (uint8) the widest angle in degrees between two rays of each
    triangulated point (``SENSOR_ANGLE`` for one lifted with depth, 0 without a point). All keypoints are matched, so that Lowe's ratio test sees the whole
    image; only those with points enter PnP. ``intrinsics``: the camera the queries are assumed to have (the
    scene's colour camera), at its own resolution. ``corrections`` (N, 4, 4): per frame ``T_given T_map^-1``, what
    takes a pose in the frame of its points (``triangulation.triangulate``'s map poses) to the given poses' frame;
    the identity where its points are lifted with depth or were not adjusted (None: all identity)."""

    offsets: np.ndarray
    descriptors: np.ndarray
    points: np.ndarray
    valid: np.ndarray
    intrinsics: Intrinsics
    words: np.ndarray
    vocabulary: Vocabulary
    sources: np.ndarray
    angles: np.ndarray
    corrections: np.ndarray | None = None
    format: str = FORMAT
    # The camera the capture's photos were taken with before the import undistorted them (``Scene.capture_camera``):
    # a query photo of that camera, as taken, is undistorted alike (``solve.query_view``); None: pinhole frames.
    capture: CaptureCamera | None = None
    # What the block was built from (``frames_fingerprint``): a build of the same frames reuses it.
    source: str = ""
    # built on first use (init=False: ``dataclasses.replace`` with other arrays builds them again, never copies them)
    _bow: BowIndex | None = dataclasses.field(default=None, init=False, repr=False, compare=False)
    _nodes: features.NodeTable | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.corrections is None:
            self.corrections = np.tile(np.eye(4), (len(self.offsets) - 1, 1, 1))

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

    @property
    def nodes(self) -> features.NodeTable:
        """The descriptors grouped by frame and first-level vocabulary node (``features.node_matches``)."""
        if self._nodes is None:
            self._nodes = features.NodeTable.build(self.descriptors, self.words // self.node_size, self.offsets,
                                                   self.vocabulary.branching)
        return self._nodes

    @property
    def node_size(self) -> int:
        """Words under one first-level node: a word's node is ``word // node_size``."""
        return self.vocabulary.n_words // self.vocabulary.branching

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
        return row_names.points(depth=DEPTH in kinds, triangulated=TRIANGULATED in kinds)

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
        """(meta, arrays) as a database file stores them: the arrays by their names in the file (``FILE_PREFIX``);
        ``from_arrays`` reads them back."""
        meta = {"format": self.format, "intrinsics": list(dataclasses.astuple(self.intrinsics)),
                "branching": self.vocabulary.branching, "levels": len(self.vocabulary.centers), "frames": self.source,
                "capture": None if self.capture is None else self.capture.to_dict()}
        arrays = {"offsets": self.offsets.astype(np.int64), "descriptors": self.descriptors,
                  "points": self.points.astype(np.float32), "valid": self.valid, "words": self.words.astype(np.int32),
                  "sources": self.sources.astype(np.uint8), "angles": self.angles.astype(np.uint8),
                  "corrections": self.corrections.astype(np.float64)}
        arrays |= {f"vocabulary_{i}": c for i, c in enumerate(self.vocabulary.centers)}
        return meta, {FILE_PREFIX + k: v for k, v in arrays.items()}

    @classmethod
    def from_arrays(cls, arrays: dict | None, meta, n: int, where: str) -> "GeometryIndex":
        """The geometry block of a database file of ``n`` frames (``file_arrays`` of the file, and its meta
        ``geometry``), checked (``check``); one line naming ``where``. Used by ``Database.load`` and by the ONNX
        Runtime script, which has no JAX."""
        if arrays is None or not isinstance(meta, dict) or not isinstance(meta.get("intrinsics"), list) or len(meta["intrinsics"]) != 6:
            raise LocalizeError(f"{where}: geometry arrays and meta 'geometry' (format, intrinsics) must come together")
        if meta.get("format") != FORMAT:
            raise LocalizeError(f"{where}: geometry format {meta.get('format', meta.get('features'))!r}, this version reads "
                                f"{FORMAT!r} (rebuild it with bin/build-db --geometry)")
        fx, fy, cx, cy, w, h = meta["intrinsics"]
        try:
            intrinsics_from_dict(dict(zip(("fx", "fy", "cx", "cy", "width", "height"), meta["intrinsics"])), "")
        except DatasetError as e:
            raise LocalizeError(f"{where}: geometry intrinsics{str(e)}") from None
        k, levels = meta.get("branching"), meta.get("levels")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in (k, levels)):
            raise LocalizeError(f"{where}: geometry branching and levels must be positive integers, got {k!r}, {levels!r}")
        needed = ["offsets", "descriptors", "points", "valid", "words", "sources", "angles", "corrections"] + [
            f"vocabulary_{i}" for i in range(levels)]
        missing = [FILE_PREFIX + m for m in needed if FILE_PREFIX + m not in arrays]
        if missing:
            raise LocalizeError(f"{where}: geometry lacks {', '.join(missing)}")
        a = {m: arrays[FILE_PREFIX + m] for m in needed}
        source, capture = meta.get("frames", ""), meta.get("capture")
        if not isinstance(source, str):
            raise LocalizeError(f"{where}: geometry 'frames' must be a fingerprint string, got {source!r}")
        if capture is not None:
            try:
                capture = CaptureCamera.from_dict(capture, "geometry 'capture'")
            except DatasetError as e:
                raise LocalizeError(f"{where}: {e}") from None
        index = cls(a["offsets"], a["descriptors"], a["points"], a["valid"],
                    Intrinsics(float(fx), float(fy), float(cx), float(cy), int(w), int(h)), a["words"],
                    Vocabulary([a[f"vocabulary_{i}"] for i in range(levels)], k), a["sources"], a["angles"],
                    a["corrections"], capture=capture, source=source)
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
        c = self.corrections
        if (c.dtype.kind != "f" or c.shape != (n, 4, 4) or not np.all(np.isfinite(c))
                or not np.allclose(c[:, 3], [0, 0, 0, 1])
                or not np.allclose(np.einsum("nji,njk->nik", c[:, :3, :3], c[:, :3, :3]), np.eye(3), atol=1e-4)):
            raise LocalizeError(f"{where}: geometry corrections must be {n} finite rigid 4x4 transforms, got "
                                f"{c.dtype} {c.shape}")


# the block's per-keypoint arrays, memory-mapped from the file where it is given: read as the queries touch them
MAPPED = ("descriptors", "points", "words", "valid", "angles")


def file_arrays(npz, path=None) -> dict | None:
    """The geometry block's arrays of an open database file (``np.load``) by their names in it, or None where it
    has no block (no ``geometry_offsets``). With the file's ``path`` the per-keypoint arrays are memory-mapped
    (``infra.npz``): a query reads only its frames' of them, so a large database's memory is its inverted file and
    match table, not its keypoints (docs/benchmarks.md, "The geometric path at scale")."""
    if FILE_PREFIX + "offsets" not in npz.files:
        return None
    mapped = memory_mapped(path, [FILE_PREFIX + m for m in MAPPED]) if path is not None else {}
    return {k: mapped[k] if k in mapped else npz[k] for k in npz.files if k.startswith(FILE_PREFIX)}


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


def frames_fingerprint(frames: Sequence[Frame], color_camera: Intrinsics, depth_camera: Intrinsics | None,
                       use_depth: bool) -> str:
    """What a geometry block is built from: the format, the frames' names, poses, own cameras, the sizes of their
    colour and depth files, the scene's cameras and whether depth is used. Equal fingerprints, equal blocks: a
    build reuses the block of an existing database (``bin/build-db``) rather than computing it again."""
    h = hashlib.sha1(f"{FORMAT}|{color_camera}|{depth_camera}|{use_depth}|{len(frames)}".encode())
    for f in frames:
        sizes = [os.path.getsize(p) if p and os.path.isfile(p) else -1 for p in (f.color_path, f.depth_path)]
        h.update(f"{f.scene}{f.name}|{f.intrinsics}|{sizes}".encode())
        h.update(np.ascontiguousarray(np.round(np.asarray(f.pose, np.float64), 9)).tobytes())
    return h.hexdigest()[:16]


def build_geometry(frames: Sequence[Frame], color_camera: Intrinsics, depth_camera: Intrinsics | None = None,
                   use_depth: bool = True, progress: bool = True, capture: CaptureCamera | None = None) -> GeometryIndex:
    """The database side: ORB keypoints of every frame's colour image at full resolution; points lifted with its
    depth where it has depth (and ``use_depth``: a sparse model's depth is too sparse for keypoints to land on),
    triangulated from the poses of all frames for those without; a vocabulary of the database's descriptors.
    ``color_camera``: the scene's colour camera (a frame's own camera overrides it, as colour and depth camera);
    ``depth_camera``: the scene's depth camera (default the colour camera: registered depth)."""
    source = frames_fingerprint(frames, color_camera, depth_camera, use_depth)
    depth_camera = depth_camera or color_camera
    uvs, descs, cams, pts, valid, sources, angles = [], [], [], [], [], [], []
    sizes = {f.scene: (color_camera.height, color_camera.width) for f in frames}

    def one(f: Frame):  # a frame's keypoints and lifted points; OpenCV and the decoders release the GIL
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
        return uv, desc, cam, full, ok

    # the frames in order, on every core (threads: the work is OpenCV's and the image decoders', outside the GIL)
    with concurrent.futures.ThreadPoolExecutor(max_workers=triangulation.workers()) as pool:
        done = pool.map(one, frames)
        for uv, desc, cam, full, ok in tqdm(done, total=len(frames), desc="database geometry: ORB keypoints",
                                             unit="frame", disable=not progress, file=sys.stderr):
            uvs.append(uv), descs.append(desc), cams.append(cam), pts.append(full), valid.append(ok)
            angles.append(np.where(ok, SENSOR_ANGLE, 0).astype(np.uint8))
            sources.append(DEPTH if ok.any() else NONE)
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in uvs])]).astype(np.int64)
    all_desc = np.concatenate(descs)
    vocab = Vocabulary.train(all_desc, levels=levels_for(len(all_desc))) if len(all_desc) else Vocabulary.empty()
    words = vocab.words(all_desc, threads=triangulation.workers())
    missing = [i for i, f in enumerate(frames) if not (use_depth and f.depth_path is not None)]
    corrections = np.tile(np.eye(4), (len(frames), 1, 1))
    if missing and len(frames) >= 2:
        poses = np.stack([f.pose for f in frames]).astype(np.float64)
        scale = _scene_scale(poses, pts, valid, [frames[i] for i in missing] if not use_depth else (), uvs, descs, cams)
        nodes = vocab.top_nodes(all_desc, triangulation.MATCH_NODES)
        triangulated, map_poses = triangulation.triangulate(
            uvs, descs, poses, cams, scale, progress, [nodes[a:b] for a, b in zip(offsets[:-1], offsets[1:])],
            vocab.branching)
        for i in missing:
            valid[i], pts[i], angles[i] = triangulated[i]
            sources[i] = TRIANGULATED if valid[i].any() else NONE
            corrections[i] = poses[i] @ np.linalg.inv(map_poses[i])
            # rigid by definition: 7-Scenes' given rotations are orthonormal only to ~3e-4
            corrections[i, :3, :3] = triangulation.nearest_rotation(corrections[i, :3, :3])
    return GeometryIndex(offsets, all_desc, np.concatenate(pts), np.concatenate(valid), color_camera,
                         words, vocab, np.asarray(sources, np.uint8), np.concatenate(angles), corrections,
                         capture=capture, source=source)


def _scene_scale(poses: np.ndarray, pts: list[np.ndarray], valid: list[np.ndarray], frames: Sequence[Frame] = (),
                 uvs: Sequence[np.ndarray] = (), descs: Sequence[np.ndarray] = (), cams: Sequence[Intrinsics] = ()) -> float:
    """The camera-to-subject distance: the median depth of the points lifted so far, else of the frames' sparse
    depth maps (a COLMAP model's observed points), else where the optical axes meet (``data.viewing``) unless the
    frames' own two-view triangulation (``two_view_depth``) says otherwise by more than 2x (cameras that walk
    forward, or look the same way: their axes meet far from what they see), else the cameras' spread."""
    depths = [np.linalg.norm(p[v] - pose[:3, 3], axis=1) for p, v, pose in zip(pts, valid, poses) if v.any()]
    if depths:
        return float(np.median(np.concatenate(depths)))
    with_depth = [f for f in frames if f.depth_path is not None]
    if with_depth:
        values = [d[d > 0] for d in (load_depth(f.depth_path) for f in with_depth[:: max(1, len(with_depth) // 30)])]
        values = np.concatenate(values) if values else np.zeros(0)
        if len(values):
            return float(np.median(values))
    scale = subject_distance(poses)
    seen = two_view_depth(uvs, descs, poses, cams) if len(uvs) == len(poses) >= 2 else None
    if seen is not None and (scale is None or not 0.5 <= scale / seen <= 2.0):
        scale = seen
    if scale is None:
        scale = float(np.median(np.linalg.norm(poses[:, :3, 3] - np.median(poses[:, :3, 3], 0), axis=1)))
    return scale if np.isfinite(scale) and scale > 0 else 1.0


TWO_VIEW_FRAMES = 20  # frames two_view_depth samples


def two_view_depth(uvs: Sequence[np.ndarray], descs: Sequence[np.ndarray], poses: np.ndarray,
                   cams: Sequence[Intrinsics], max_px: float = 4.0) -> float | None:
    """The median depth of the ORB matches of up to ``TWO_VIEW_FRAMES`` frames with their next frame in capture
    order that is at least 2 deg or 1 % of the walk away, triangulated with the given poses (``cv2.triangulatePoints``),
    kept where in front of both cameras and within ``max_px`` (at 640 px wide) of both keypoints; None where no pair
    gives 20 such points."""
    n = len(poses)
    c = poses[:, :3, 3]
    walk = float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1))) or 1.0
    depths = []
    for a in np.unique(np.linspace(0, n - 2, min(TWO_VIEW_FRAMES, n - 1)).round().astype(int)):
        rel_angle = np.degrees(np.arccos(np.clip(np.einsum("ij,nij->n", poses[a, :3, :3], poses[a + 1:, :3, :3]) / 2 - 0.5, -1, 1)))
        far = np.flatnonzero((np.linalg.norm(c[a + 1:] - c[a], axis=1) > 0.01 * walk) | (rel_angle > 2.0))
        if not len(far) or descs[a] is None or not len(descs[a]):
            continue
        b = a + 1 + int(far[0])
        if descs[b] is None or not len(descs[b]):
            continue
        m = features.ratio_matches(descs[a], descs[b])
        if len(m) < 20:
            continue
        proj = [cams[i].K @ np.linalg.inv(poses[i])[:3] for i in (a, b)]
        xa, xb = uvs[a][m[:, 0]].astype(np.float64), uvs[b][m[:, 1]].astype(np.float64)
        hom = cv2.triangulatePoints(proj[0], proj[1], xa.T, xb.T)
        world = (hom[:3] / np.where(np.abs(hom[3]) > 1e-12, hom[3], np.nan)).T
        ok = np.all(np.isfinite(world), axis=1)
        for i, x in ((a, xa), (b, xb)):
            cam_pts = (np.linalg.inv(poses[i]) @ np.c_[np.nan_to_num(world), np.ones(len(world))].T)[:3].T
            pix = cam_pts @ cams[i].K.T
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(pix[:, :2] / pix[:, 2:3] - x, axis=1)
            ok &= (cam_pts[:, 2] > 0) & (err < max_px * cams[i].width / 640.0)
            if i == a:
                depth = cam_pts[:, 2]
        if ok.sum() >= 20:
            depths.append(float(np.median(depth[ok])))
    return float(np.median(depths)) if depths else None
