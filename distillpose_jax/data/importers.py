"""Capture formats -> the 7-Scenes layout: TUM RGB-D sequences, nerfstudio ``transforms.json``, COLMAP models.

Each importer writes ``OUT/seq-01`` (training frames) and ``OUT/seq-02`` (test frames, every ``test_every``-th
frame in capture order), ``TrainSplit.txt`` / ``TestSplit.txt``, ``intrinsics.json``, and per frame
``frame-XXXXXX.color.png`` (or ``.color.jpg``: a JPEG or PNG source is copied as it is),
``frame-XXXXXX.depth.png`` (uint16 millimetres, 65535 = no depth) where the source has depth,
``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, metres, OpenCV axes), and ``frame-XXXXXX.intrinsics.json`` for
a frame whose camera is not the scene's (the most common one, in ``intrinsics.json``). It returns a report of
what it converted, the convention change it applied and every frame it skipped with the reason.

* TUM RGB-D (``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` with ``timestamp tx ty tz qx qy qz qw``; depth
  PNGs at 5000 per metre): colour, depth and ground truth are associated by timestamp as the benchmark's
  ``associate.py`` does (candidate pairs within ``max_difference`` seconds, matched greedily by smallest
  difference, each entry used once). TUM's ground truth is already camera-to-world with OpenCV camera axes;
  only the quaternion order changes (x y z w -> w x y z).
* nerfstudio: ``transforms.json`` with camera-to-world matrices in OpenGL axes (x right, y up, z backwards)
  -> OpenCV (x right, y down, z forward): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. Intrinsics ``fl_x fl_y cx cy
  w h`` (global or per frame), or instant-ngp's ``camera_angle_x`` alone. Depth (``depth_file_path``) is read as uint16 in
  ``depth_unit_scale_factor`` metres per unit (nerfstudio's default 1e-3).
* COLMAP: a sparse model (``cameras``, ``images``, ``points3D``, ``.txt`` or ``.bin``; read with pycolmap) and
  its image folder. COLMAP stores world-to-camera poses (``QW QX QY QZ TX TY TZ``); they are inverted, and
  multiplied by ``scale`` (metres per model unit: an SfM model's scale is arbitrary unless it was
  georegistered). COLMAP's pixel centres are at +0.5 (its principal point is measured from the image corner),
  so ``cx, cy`` lose 0.5. Only undistorted models (PINHOLE, SIMPLE_PINHOLE; any number of cameras) are
  accepted: run ``colmap image_undistorter`` first. There is no depth; each frame gets a sparse depth map instead, the
  camera-frame depth of every 3D point the image observes at the pixel where it observes it, and
  ``intrinsics.json`` says ``"depth": "sparse"``. Frustum overlaps for mining are then the fraction of image
  a's observed points that project inside image b (the depth formula evaluated at those points only), which
  is what a dense depth map gives at its sampled pixels, restricted to textured, triangulated places: it ignores
  walls without features and counts a point that is occluded in b as visible.
"""

from __future__ import annotations

import collections
import json
import shutil
from pathlib import Path

import cv2
import jax
import numpy as np

from distillpose_jax import atomic
from distillpose_jax import geometry
from distillpose_jax.data.sevenscenes import (
    MAX_TRANSLATION_M,
    DatasetError,
    Intrinsics,
    write_frame_intrinsics,
    write_intrinsics,
)

TUM_DEPTH_PER_METRE = 5000.0
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the TUM benchmark's ROS default; fr1/2/3 differ slightly
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def _list_tum_folder(folder: Path) -> list[tuple[float, list[str]]]:
    """A TUM list read off a folder of timestamped files (``rgb/1305031102.175304.png``) where ``rgb.txt`` is
    missing: each image's timestamp is its name."""
    out = []
    for f in sorted(folder.iterdir()):
        try:
            stamp = float(f.stem)
        except ValueError:
            continue
        if f.suffix.lower() in (".png", ".jpg", ".jpeg"):
            out.append((stamp, [f"{folder.name}/{f.name}"]))
    return out


def _read_tum_list(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    if not path.is_file() and columns == 2 and path.with_suffix("").is_dir():  # rgb/ or depth/ without its list
        listed = _list_tum_folder(path.with_suffix(""))
        if listed:
            return listed
    if not path.is_file():
        raise DatasetError(f"{path}: not found (a TUM RGB-D sequence has rgb.txt, depth.txt and groundtruth.txt)")
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        cols = line.split()
        if not cols or cols[0].startswith("#"):
            continue
        if len(cols) != columns:
            raise DatasetError(f"{path}:{lineno}: expected {columns} columns, got {len(cols)}")
        try:
            out.append((float(cols[0]), cols[1:]))
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: timestamp {cols[0]!r} is not a number") from None
    return out


def _check_ground_truth(gt: list[tuple[float, list[str]]], path: Path) -> None:
    """Every ground-truth value a finite number, and no timestamp given twice with different poses (which pose
    a frame gets would otherwise depend on the association's tie-breaking)."""
    seen: dict[float, list[str]] = {}
    for k, (t, vals) in enumerate(gt):
        try:
            nums = [float(v) for v in vals]
        except ValueError:
            raise DatasetError(f"{path}: pose {k + 1} (timestamp {t}) has a value that is not a number") from None
        if not np.isfinite(nums).all() or not np.isfinite(t):
            raise DatasetError(f"{path}: pose {k + 1} (timestamp {t}) has a non-finite value")
        if max(abs(v) for v in nums[:3]) > MAX_TRANSLATION_M:
            raise DatasetError(f"{path}: pose {k + 1} (timestamp {t}) has a translation beyond 1e5 m")
        if t in seen and seen[t] != vals:
            raise DatasetError(f"{path}: timestamp {t} is given twice with different poses")
        seen[t] = vals


def associate(first: list[float], second: list[float], max_difference: float) -> list[tuple[int, int]]:
    """Index pairs (i, j), each index used once, matched greedily by smallest |t_i - t_j| <= max_difference
    (the rule of the TUM benchmark's associate.py); returned in the order of ``first``."""
    a, b = np.asarray(first, np.float64), np.asarray(second, np.float64)
    if not len(a) or not len(b):
        return []
    diff = np.abs(a[:, None] - b[None])
    ii, jj = np.nonzero(diff <= max_difference)
    order = np.argsort(diff[ii, jj], kind="stable")
    used_a, used_b, pairs = set(), set(), []
    for k in order:
        i, j = int(ii[k]), int(jj[k])
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def _colmap_camera(cid, cam, src: Path):
    """(pinhole Intrinsics, Undistorter or None) of a COLMAP camera, its numbers checked; OpenCV convention
    (COLMAP puts pixel centres at +0.5)."""
    name, p = cam.model_name, [float(v) for v in cam.params]
    if name not in COLMAP_PINHOLE and name not in COLMAP_DISTORTED:
        raise DatasetError(f"{src}: camera {cid} is {name}, which this importer cannot undistort (PINHOLE, "
                           f"SIMPLE_PINHOLE, {', '.join(COLMAP_DISTORTED)}); run colmap image_undistorter first")
    w, h = int(cam.width), int(cam.height)
    fx, fy, cx, cy, *rest = (COLMAP_PINHOLE[name](p) if name in COLMAP_PINHOLE else COLMAP_DISTORTED[name](p))
    if not (all(np.isfinite([fx, fy, cx, cy])) and fx > 0 and fy > 0 and w > 0 and h > 0):
        raise DatasetError(f"{src}: camera {cid} ({name}) has fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g} {w}x{h}: focal "
                           "lengths and size must be positive and finite")
    if not rest:
        return Intrinsics(fx, fy, cx - 0.5, cy - 0.5, w, h), None
    model, coeffs = rest
    bad = {k: v for k, v in coeffs.items() if not np.isfinite(v) or abs(v) > MAX_DISTORTION}
    if bad:
        raise DatasetError(f"{src}: camera {cid} ({name}) has distortion {', '.join(f'{k}={v:g}' for k, v in bad.items())}, "
                           f"beyond |{MAX_DISTORTION:g}|: not a lens this importer can undistort")
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]], np.float64)
    und = Undistorter(model, K, coeffs, (w, h))
    return Intrinsics(float(und.K[0, 0]), float(und.K[1, 1]), float(und.K[0, 2]), float(und.K[1, 2]), w, h), und


class Undistorter:
    """Maps a distorted camera (OpenCV's radial-tangential ``k1 k2 p1 p2 [k3]``, or its fisheye model ``k1..k4``)
    to a pinhole one with the same size, by OpenCV's own undistortion maps: ``K`` is the new pinhole matrix,
    chosen so that every output pixel sees the scene (no black border). Colour is resampled bilinearly, depth
    with the nearest source pixel (interpolating depth across an edge would invent surfaces)."""

    def __init__(self, model: str, K: np.ndarray, coeffs: dict, size: tuple[int, int]):
        w, h = size
        if model == "OPENCV_FISHEYE":
            d = np.array([coeffs.get(k, 0.0) for k in ("k1", "k2", "k3", "k4")], np.float64)
            self.K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, d, (w, h), np.eye(3), balance=0.0)
            self.maps = cv2.fisheye.initUndistortRectifyMap(K, d, np.eye(3), self.K, (w, h), cv2.CV_32FC1)
        else:
            d = np.array([coeffs.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")], np.float64)
            self.K = cv2.getOptimalNewCameraMatrix(K, d, (w, h), 0.0)[0]
            self.maps = cv2.initUndistortRectifyMap(K, d, None, self.K, (w, h), cv2.CV_32FC1)

    def __call__(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _write_frame(seq_dir: Path, index: int, color_src: Path, pose: np.ndarray, depth_mm: np.ndarray | None,
                 undistort: Undistorter | None = None, own: Intrinsics | None = None,
                 depth_undistorted: bool = False) -> None:
    """One frame. Colour keeps its encoding where it can: a PNG or JPEG source is copied byte for byte; an
    undistorted JPEG is written as JPEG (quality 95), anything else as PNG. ``own``: this frame's camera where
    it is not the scene's (``frame-XXXXXX.intrinsics.json``)."""
    stem = seq_dir / f"frame-{index:06d}"
    suffix = color_src.suffix.lower()
    ext = ".color.jpg" if suffix in (".jpg", ".jpeg") else ".color.png"
    if undistort is None and suffix in (".png", ".jpg", ".jpeg"):  # decodable: the importers kept only those
        with atomic.atomic_path(str(stem) + ext) as tmp:
            shutil.copyfile(color_src, tmp)
    else:
        img = cv2.imread(str(color_src), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{color_src}: unreadable colour image")
        atomic.imwrite(str(stem) + ext, undistort(img) if undistort is not None else img,
                       [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".color.jpg" else None)
    if depth_mm is not None:
        d = depth_mm.copy() if undistort is None or depth_undistorted else undistort(depth_mm, nearest=True)
        d[d == 0] = 65535
        atomic.imwrite(str(stem) + ".depth.png", d)
    atomic.savetxt(str(stem) + ".pose.txt", pose, fmt="%.12e")
    if own is not None:
        write_frame_intrinsics(stem, own)


def decodable(frames: list, skipped: list, where: Path, sizes: dict | None = None) -> list:
    """``frames`` whose colour image decodes (checked at 1/8 size, which is cheap); each other one is a frame
    the capture lost, like an absent one: appended to ``skipped`` with the reason, not fatal. None left is.
    ``sizes``: camera key -> (width, height) the model says each image has; an image of another size is refused
    in one line naming both (a model's images taken from the wrong folder are silently wrong otherwise)."""
    kept = []
    for fr in frames:
        img = cv2.imread(str(fr[0]), cv2.IMREAD_UNCHANGED if sizes else cv2.IMREAD_REDUCED_COLOR_8)
        if img is None:
            skipped.append(f"{fr[0]}: unreadable colour image")
            continue
        if sizes and (img.shape[1], img.shape[0]) != tuple(sizes[fr[-1]]):
            w, h = sizes[fr[-1]]
            raise DatasetError(f"{fr[0]}: image is {img.shape[1]}x{img.shape[0]}, but its camera {fr[-1]} in {where} is "
                               f"{w}x{h}: the model's images are elsewhere (--images DIR; an undistorted model's are "
                               "PROJECT/dense/images)")
        kept.append(fr)
    if frames and not kept:
        raise DatasetError(f"{where}: no colour image could be decoded; skipped: {skipped[-3:]}")
    return kept


def auto_test_every(n_frames: int) -> int:
    """Every how many frames a query where the user gave no --test-every: 10, or fewer for a small capture so
    that it still has queries (7 frames: every 2nd; 16: every 5th)."""
    return min(10, max(2, n_frames // 3))


def _write_scene(out: Path, frames: list, cameras: dict, test_every: int | None, sparse_depth: bool = False,
                 units: str = "m", depth_undistorted: bool = False) -> dict:
    """``frames``: (colour path, pose, depth in mm or None, camera key), their colour images ``decodable``;
    ``cameras``: key -> (pinhole Intrinsics after undistortion, Undistorter or None). The most common camera is
    the scene's (``intrinsics.json``); a frame with another one gets its own ``frame-XXXXXX.intrinsics.json``."""
    if not frames:
        raise DatasetError(f"{out}: no frame to write")
    chosen = test_every is None
    test_every = auto_test_every(len(frames)) if chosen else test_every
    if test_every < 2:
        raise DatasetError(f"--test-every must be >= 2 (every N-th frame becomes a query), got {test_every}")
    if len(frames) < test_every:
        raise DatasetError(f"--test-every {test_every} with {len(frames)} frames would make no query: give at most "
                           f"--test-every {max(len(frames), 2)}" + ("" if len(frames) >= 2 else
                                                                    " (and a capture needs at least 2 frames)"))
    counts = collections.Counter(key for *_, key in frames)
    scene_intr = cameras[counts.most_common(1)[0][0]][0]
    seqs = {"seq-01": [], "seq-02": []}
    for k, fr in enumerate(frames):
        seqs["seq-02" if k % test_every == test_every - 1 else "seq-01"].append(fr)
    own_cameras = 0
    for name, items in seqs.items():
        d = out / name
        d.mkdir(parents=True, exist_ok=True)
        for i, (color, pose, depth, key) in enumerate(items):
            intr, undistort = cameras[key]
            own = intr if intr != scene_intr else None
            own_cameras += own is not None
            _write_frame(d, i, color, pose, depth, undistort, own, depth_undistorted)
    atomic.write_text(out / "TrainSplit.txt", "sequence1\n")
    atomic.write_text(out / "TestSplit.txt", "sequence2\n")
    write_intrinsics(out, scene_intr, sparse_depth, units)
    return {"units": units, "test_every": test_every, "test_every_chosen": chosen, "train": len(seqs["seq-01"]), "test": len(seqs["seq-02"]), "cameras": len(counts),
            "frames_with_own_camera": own_cameras}


def import_tum(src: str | Path, out: str | Path, test_every: int | None = None, max_difference: float = 0.02,
               intrinsics: tuple[float, float, float, float] = TUM_DEFAULT_INTRINSICS) -> dict:
    """A TUM RGB-D sequence folder -> ``out`` in the 7-Scenes layout; returns the report."""
    src, out = Path(src), Path(out)
    rgb = _read_tum_list(src / "rgb.txt", 2)
    # an RGB-only recording with ground truth is a depth-free scene
    has_depth = (src / "depth.txt").is_file() or bool((src / "depth").is_dir() and _list_tum_folder(src / "depth"))
    depth = _read_tum_list(src / "depth.txt", 2) if has_depth else []
    gt = _read_tum_list(src / "groundtruth.txt", 8)
    _check_ground_truth(gt, src / "groundtruth.txt")
    rd = associate([t for t, _ in rgb], [t for t, _ in depth], max_difference) if has_depth else \
        [(i, None) for i in range(len(rgb))]
    if not rd:
        raise DatasetError(f"{src}: no colour image has a depth image within {max_difference} s "
                           "(timestamps of rgb.txt and depth.txt do not match)")
    rg = dict(associate([t for t, _ in rgb], [t for t, _ in gt], max_difference))
    skipped, frames = [], []
    matched_rgb = {i for i, _ in rd}
    skipped += [f"{rgb[i][1][0]}: no depth within {max_difference} s" for i in range(len(rgb)) if i not in matched_rgb]
    for i, j in rd:
        name = rgb[i][1][0]
        if i not in rg:
            skipped.append(f"{name}: no ground-truth pose within {max_difference} s")
            continue
        tx, ty, tz, qx, qy, qz, qw = (float(v) for v in gt[rg[i]][1])
        q = np.array([qw, qx, qy, qz])
        if not np.isfinite(q).all() or abs(np.linalg.norm(q) - 1.0) > 1e-3:
            skipped.append(f"{name}: ground-truth quaternion is not unit ({np.linalg.norm(q):.4g})")
            continue
        pose = np.eye(4)
        with jax.enable_x64(True):  # file conversion keeps every digit the source has
            pose[:3, :3] = np.asarray(geometry.quat_to_rotmat(q / np.linalg.norm(q)))
        pose[:3, 3] = (tx, ty, tz)
        color = src / name
        if j is None:
            if not color.is_file():
                raise DatasetError(f"{color}: named in rgb.txt but not found")
            frames.append((color, pose, None, None))
            continue
        dpath = src / depth[j][1][0]
        for f, what in ((color, "rgb.txt"), (dpath, "depth.txt")):
            if not f.is_file():
                raise DatasetError(f"{f}: named in {what} but not found")
        raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise DatasetError(f"{dpath}: depth must be a 16-bit PNG (TUM: 5000 per metre)")
        mm = np.round(raw.astype(np.float64) * (1000.0 / TUM_DEPTH_PER_METRE)).astype(np.uint16)
        frames.append((color, pose, mm, None))
    if not frames:
        raise DatasetError(f"{src}: no frame has colour, depth and a ground-truth pose; skipped: {skipped[:3]}")
    frames = decodable(frames, skipped, src)
    h, w = cv2.imread(str(frames[0][0]), cv2.IMREAD_UNCHANGED).shape[:2]
    fx, fy, cx, cy = intrinsics
    counts = _write_scene(out, frames, {None: (Intrinsics(fx, fy, cx, cy, w, h), None)}, test_every)
    convention = ("TUM ground truth is camera-to-world in OpenCV axes already; quaternion reordered "
                  "(qx qy qz qw -> w x y z), " + ("depth rescaled from 5000/m to millimetres" if has_depth else
                                                  "no depth.txt: a depth-free scene (pairs and quadruplets from poses "
                                                  "with an assumed depth)"))
    return {"format": "tum", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
CAMERA_MODELS = ("OPENCV", "OPENCV_FISHEYE")


def import_nerfstudio(src: str | Path, out: str | Path, test_every: int | None = None, scale: float | None = None) -> dict:
    """A nerfstudio dataset (``transforms.json`` + images) -> ``out`` in the 7-Scenes layout; returns the report.

    ``camera_model`` OPENCV (``k1 k2 p1 p2 [k3]``) or OPENCV_FISHEYE (``k1..k4``) with non-zero coefficients:
    the images (and depth) are undistorted into pinhole images by OpenCV and the new intrinsics written.
    ``scale``: metres per unit of the capture's translations (a capture from SfM has an arbitrary scale); depth
    is already in metres through ``depth_unit_scale_factor`` and is not rescaled. Without ``scale`` and without
    depth the scene's unit is unknown ("units" in its intrinsics.json: errors are reported in its own units).
    """
    known_scale = scale is not None
    scale = 1.0 if scale is None else scale
    if not (np.isfinite(scale) and scale > 0):
        raise DatasetError(f"--scale must be a positive number of metres per unit, got {scale}")
    src, out = Path(src), Path(out)
    tf = src / "transforms.json" if src.is_dir() else src
    root = tf.parent
    if not tf.is_file():
        raise DatasetError(f"{tf}: not found (a nerfstudio dataset has transforms.json)")
    try:
        meta = json.loads(tf.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{tf}: not JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise DatasetError(f"{tf}: expected a JSON object with a 'frames' list")
    entries = meta["frames"]
    depth_scale = _json_number(meta.get("depth_unit_scale_factor", 1e-3), f"{tf}: depth_unit_scale_factor")
    frames, skipped, cameras = [], [], {}
    for k, fr in enumerate(entries):
        if not isinstance(fr, dict):
            raise DatasetError(f"{tf}: frame {k} must be a JSON object, got {type(fr).__name__}")
        if not isinstance(fr.get("file_path"), str) or not fr["file_path"]:
            raise DatasetError(f"{tf}: frame {k} has no file_path")
        color = root / fr["file_path"]
        if not color.is_file():  # a capture with absent frames is normal: skipped and listed, not fatal
            skipped.append(f"{fr['file_path']} (frame {k}): image not found")
            continue
        try:
            this = _nerfstudio_camera(fr, meta, color, f"{tf}: frame {k}")
        except _Unreadable as e:
            skipped.append(f"{fr['file_path']} (frame {k}): {e}")
            continue
        model = fr.get("camera_model", meta.get("camera_model", "OPENCV"))
        if model not in CAMERA_MODELS:
            raise DatasetError(f"{tf}: frame {k} camera_model {model!r} is not one of {', '.join(CAMERA_MODELS)}")
        coeffs = {}
        for key in DISTORTION_KEYS:
            v = fr.get(key, meta.get(key))
            if v is not None:
                coeffs[key] = _json_number(v, f"{tf}: frame {k}: {key}")
        try:
            c2w = np.asarray(fr.get("transform_matrix"), np.float64)
        except (TypeError, ValueError):
            c2w = np.zeros(0)
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise DatasetError(f"{tf}: frame {k} transform_matrix must be a finite 4x4 matrix")
        r = c2w[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(r) - 1) > 1e-3:
            raise DatasetError(f"{tf}: frame {k} transform_matrix's rotation is not orthonormal (scale "
                               f"{np.cbrt(abs(np.linalg.det(r))):.4g}, det {np.linalg.det(r):.4g}): a scaled or "
                               "mirrored pose; export camera-to-world poses with a pure rotation")
        key = (this, model, tuple(sorted((c, v) for c, v in coeffs.items() if v != 0)))
        if key not in cameras:  # one undistortion map per distinct camera, not per frame
            if key[2]:
                und = Undistorter(model, this.K, dict(key[2]), (this.width, this.height))
                K = und.K
                pinhole = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), this.width, this.height)
            else:
                und, pinhole = None, this
            cameras[key] = (pinhole, und)
        depth = None
        if fr.get("depth_file_path"):
            dpath = root / fr["depth_file_path"]
            raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16:
                raise DatasetError(f"{dpath}: depth must be a 16-bit PNG")
            if raw.shape != (this.height, this.width):
                raise DatasetError(f"{dpath}: depth is {raw.shape[1]}x{raw.shape[0]}, frame {k}'s camera is "
                                   f"{this.width}x{this.height}")
            depth = np.round(raw.astype(np.float64) * depth_scale * 1000.0).astype(np.uint16)
        pose = c2w @ OPENGL_TO_OPENCV
        pose[:3, 3] *= scale
        if np.abs(pose[:3, 3]).max() > MAX_TRANSLATION_M:
            raise DatasetError(f"{tf}: frame {k} translation {pose[:3, 3].tolist()} m is beyond 1e5 m (check --scale)")
        frames.append((color, pose, depth, key))
    if not frames:
        raise DatasetError(f"{tf}: no frame could be imported; skipped: {skipped[:3]}")
    frames = decodable(frames, skipped, tf)
    metric = known_scale or any(d is not None for _, _, d, _ in frames)
    counts = _write_scene(out, frames, cameras, test_every, units="m" if metric else "units")
    distorted = [(model, co, pinhole) for (_, model, co), (pinhole, und) in cameras.items() if und is not None]
    note = "".join(f"; {model} distortion ({', '.join(f'{c}={v:g}' for c, v in co)}) removed by OpenCV: pinhole "
                   f"fx={p.fx:.2f} fy={p.fy:.2f} cx={p.cx:.2f} cy={p.cy:.2f}" for model, co, p in distorted[:3])
    if len(distorted) > 3:
        note += f"; and {len(distorted) - 3} more distorted cameras"
    if counts["frames_with_own_camera"]:
        note += (f"; {counts['cameras']} cameras: {counts['frames_with_own_camera']} frames carry their own "
                 "(frame-XXXXXX.intrinsics.json)")
    has_depth = any(d is not None for _, _, d, _ in frames)
    convention = ("camera-to-world OpenGL axes -> OpenCV (c2w @ diag(1, -1, -1, 1))"
                  + ("; depth to millimetres" if has_depth else "; no depth")
                  + (f"; translations x {scale:g} m per unit" if known_scale else
                     "" if metric else "; scale unknown (no --scale, no depth): errors in the capture's units") + note)
    return {"format": "nerfstudio", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


class _Unreadable(Exception):
    """A frame whose image cannot be read: skipped and listed, like an absent one."""


def _nerfstudio_camera(fr: dict, meta: dict, color: Path, where: str) -> Intrinsics:
    """The frame's pinhole camera: ``fl_x fl_y cx cy w h`` per frame or global; instant-ngp files may give only
    ``camera_angle_x`` (``fl_x = w / (2 tan(angle_x / 2))``; ``camera_angle_y`` or ``fl_y = fl_x``), leave out
    ``cx``, ``cy`` (the image centre) and ``w``, ``h`` (read from the image)."""
    def get(key):
        v = fr.get(key, meta.get(key))
        return None if v is None else _json_number(v, f"{where}: {key}")

    w, h = get("w"), get("h")
    if w is None or h is None:
        img = cv2.imread(str(color), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise _Unreadable("unreadable image")
        h, w = (float(x) for x in img.shape[:2])
    fx, fy = get("fl_x"), get("fl_y")
    ax, ay = get("camera_angle_x"), get("camera_angle_y")
    if fx is None and ax is not None:
        if not 0 < ax < np.pi:
            raise DatasetError(f"{where}: camera_angle_x must be in (0, pi) radians, got {ax}")
        fx = 0.5 * w / np.tan(0.5 * ax)
    if fy is None and ay is not None:
        if not 0 < ay < np.pi:
            raise DatasetError(f"{where}: camera_angle_y must be in (0, pi) radians, got {ay}")
        fy = 0.5 * h / np.tan(0.5 * ay)
    if fx is None:
        raise DatasetError(f"{where} lacks fl_x (or camera_angle_x), per frame or global")
    fy = fx if fy is None else fy
    cx, cy = get("cx"), get("cy")
    cx = w / 2 if cx is None else cx
    cy = h / 2 if cy is None else cy
    if w != int(w) or h != int(h) or w <= 0 or h <= 0 or fx <= 0 or fy <= 0:
        raise DatasetError(f"{where}: w, h must be positive whole pixels and fl_x, fl_y positive, got w={w:g} h={h:g} "
                           f"fl_x={fx:g} fl_y={fy:g}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(w), int(h))


def _json_number(v, where: str) -> float:
    """A JSON number (not a boolean, string or null), finite: one line naming ``where`` otherwise."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise DatasetError(f"{where} must be a finite number, got {v!r}")
    return float(v)


COLMAP_PINHOLE = {"PINHOLE": lambda p: (p[0], p[1], p[2], p[3]), "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2])}
# COLMAP's distorted camera models as (fx, fy, cx, cy, OpenCV model, coefficients): the radial-tangential ones are
# OpenCV's own model with some coefficients zero, the fisheye ones OpenCV's equidistant fisheye (COLMAP's
# RADIAL_FISHEYE / SIMPLE_RADIAL_FISHEYE are OPENCV_FISHEYE with k3 = k4 = 0, resp. k2 = k3 = k4 = 0).
COLMAP_DISTORTED = {
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], "OPENCV", {"k1": p[3]}),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], "OPENCV", {"k1": p[3], "k2": p[4]}),
    "OPENCV": lambda p: (p[0], p[1], p[2], p[3], "OPENCV", dict(zip(("k1", "k2", "p1", "p2"), p[4:8]))),
    "FULL_OPENCV": lambda p: (p[0], p[1], p[2], p[3], "OPENCV",
                              dict(zip(("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), p[4:12]))),
    "SIMPLE_RADIAL_FISHEYE": lambda p: (p[0], p[0], p[1], p[2], "OPENCV_FISHEYE", {"k1": p[3]}),
    "RADIAL_FISHEYE": lambda p: (p[0], p[0], p[1], p[2], "OPENCV_FISHEYE", {"k1": p[3], "k2": p[4]}),
    "OPENCV_FISHEYE": lambda p: (p[0], p[1], p[2], p[3], "OPENCV_FISHEYE", dict(zip(("k1", "k2", "k3", "k4"), p[4:8]))),
}
MAX_DISTORTION = 1.0  # |k| beyond this is not a lens (k1 = 1e6 gave a focal of 6.8e7 after undistortion)


def default_colmap_images(model: Path) -> Path:
    """Where COLMAP put a model's images: ``MODEL/../images`` beside an undistorted model (``dense/sparse``,
    ``dense/images``), else ``MODEL/../../images`` (``project/sparse/0``, ``project/images``)."""
    beside = model.parent / "images"
    return beside if beside.is_dir() else model.parent.parent / "images"


def import_colmap(src: str | Path, out: str | Path, test_every: int | None = None, images: str | Path | None = None,
                  scale: float | None = None) -> dict:
    """A COLMAP sparse model folder -> ``out`` in the 7-Scenes layout with sparse depth; returns the report.

    ``images``: the image folder the model's image names are relative to (default: ``src/../images`` where that
    folder exists, as COLMAP's undistorter writes ``dense/sparse`` beside ``dense/images``, else ``src/../../images``,
    COLMAP's ``project/sparse/0`` + ``project/images``). Frames are written in image-name order.
    """
    import pycolmap  # the maintained reader of both model formats; only this importer needs it

    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise DatasetError(f"{src}: not a folder (a COLMAP model folder has cameras, images and points3D .txt or .bin)")
    found = [n for n in ("cameras", "images", "points3D") if (src / f"{n}.bin").is_file() or (src / f"{n}.txt").is_file()]
    if len(found) < 3:
        missing = sorted({"cameras", "images", "points3D"} - set(found))
        raise DatasetError(f"{src}: {', '.join(m + '.bin/.txt' for m in missing)} not found (a COLMAP sparse model)")
    known_scale = scale is not None  # an SfM model's scale is arbitrary unless the user gives it
    scale = 1.0 if scale is None else scale
    if not (np.isfinite(scale) and scale > 0):
        raise DatasetError(f"--scale must be a positive number of metres per model unit, got {scale}")
    try:
        rec = pycolmap.Reconstruction(str(src))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError on malformed files
        raise DatasetError(f"{src}: pycolmap could not read the model ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    img_dir = Path(images) if images else default_colmap_images(src)
    if not img_dir.is_dir():
        raise DatasetError(f"{img_dir}: image folder not found (pass --images DIR)")
    cams = {cid: cam for cid, cam in rec.cameras.items()}
    if not cams:
        raise DatasetError(f"{src}: the model has no camera")
    cameras = {}  # camera id -> (pinhole Intrinsics, Undistorter or None): COLMAP often has one camera per image
    distorted = []
    for cid, cam in cams.items():
        cameras[cid] = _colmap_camera(cid, cam, src)
        if cameras[cid][1] is not None:
            distorted.append(f"camera {cid} {cam.model_name} ({', '.join(f'{v:.4g}' for v in cam.params[3:])}) "
                             f"-> pinhole fx={cameras[cid][0].fx:.2f} fy={cameras[cid][0].fy:.2f}")
    points = {pid: np.asarray(p.xyz, np.float64) for pid, p in rec.points3D.items()}
    frames, skipped, n_obs = [], [], []
    for img in sorted(rec.images.values(), key=lambda im: im.name):
        if not img.has_pose:
            skipped.append(f"{img.name}: not registered in the model (no pose)")
            continue
        color = img_dir / img.name
        if not color.is_file():  # absent frames are normal: skipped and listed
            skipped.append(f"{img.name}: not found in {img_dir}")
            continue
        intr = cameras[img.camera_id][0]  # the output (pinhole, undistorted) camera: depth is written in its pixels
        cw = np.asarray(img.cam_from_world().matrix(), np.float64)  # 3x4 world -> camera
        if not np.all(np.isfinite(cw)) or abs(np.linalg.det(cw[:, :3]) - 1.0) > 1e-3:
            raise DatasetError(f"{src}: image {img.name}'s rotation is not a rotation (det {np.linalg.det(cw[:, :3]):.4g}; "
                               "a quaternion that is not unit?)")
        r_cw, t_cw = cw[:, :3], cw[:, 3]
        pose = np.eye(4)
        pose[:3, :3] = r_cw.T
        pose[:3, 3] = -r_cw.T @ t_cw * scale
        depth = np.zeros((intr.height, intr.width), np.float64)
        obs = [points[p2.point3D_id] for p2 in img.points2D if p2.has_point3D() and p2.point3D_id in points]
        for xyz in obs:  # projected by the output camera: exact for undistorted and distorted models alike
            x_cam = r_cw @ xyz + t_cw
            z = x_cam[2] * scale
            if x_cam[2] <= 0:
                continue
            u = int(np.floor(intr.fx * x_cam[0] / x_cam[2] + intr.cx + 0.5))  # OpenCV pixel u covers [u - 0.5, u + 0.5)
            v = int(np.floor(intr.fy * x_cam[1] / x_cam[2] + intr.cy + 0.5))
            if 0 <= u < intr.width and 0 <= v < intr.height:
                mm = z * 1000.0
                if mm < 65535 and (depth[v, u] == 0 or mm < depth[v, u]):
                    depth[v, u] = mm
        n_obs.append(int(np.count_nonzero(depth)))
        frames.append((color, pose, np.round(depth).astype(np.uint16), img.camera_id))
    if not frames:
        raise DatasetError(f"{src}: no registered image; skipped: {skipped[:3]}")
    frames = decodable(frames, skipped, src, {cid: (cam.width, cam.height) for cid, cam in cams.items()})
    counts = _write_scene(out, frames, cameras, test_every, sparse_depth=True, units="m" if known_scale else "units",
                          depth_undistorted=True)
    return {"format": "colmap", "frames": len(frames), **counts, "skipped": skipped,
            "convention": "COLMAP world-to-camera inverted to camera-to-world"
                          + (f", times scale {scale:g} m per unit; " if known_scale else
                             " (scale unknown without --scale: errors in the model's units); ") +
                          f"images from {img_dir}; cx, cy - 0.5 (COLMAP pixel centres at +0.5); sparse depth from the observed 3D points "
                          f"(median {int(np.median(n_obs))} per frame)"
                          + "".join(f"; {d} removed by OpenCV" for d in distorted[:3])
                          + (f"; and {len(distorted) - 3} more distorted cameras" if len(distorted) > 3 else "")
                          + (f"; {counts['cameras']} cameras: {counts['frames_with_own_camera']} frames carry their "
                             "own (frame-XXXXXX.intrinsics.json)" if counts["frames_with_own_camera"] else "")}


IMPORTERS = {"tum": import_tum, "nerfstudio": import_nerfstudio, "colmap": import_colmap}
