"""Capture formats -> the 7-Scenes layout: TUM RGB-D sequences, nerfstudio ``transforms.json``, COLMAP models.

Each importer writes ``OUT/seq-01`` (training frames) and ``OUT/seq-02`` (test frames, every ``test_every``-th
frame in capture order), ``TrainSplit.txt`` / ``TestSplit.txt``, ``intrinsics.json``, and per frame
``frame-XXXXXX.color.png``, ``frame-XXXXXX.depth.png`` (uint16 millimetres, 65535 = no depth) where the source
has depth, and ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, metres, OpenCV axes). It returns a report of what
it converted, the convention change it applied and every frame it skipped with the reason.

* TUM RGB-D (``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` with ``timestamp tx ty tz qx qy qz qw``; depth
  PNGs at 5000 per metre): colour, depth and ground truth are associated by timestamp as the benchmark's
  ``associate.py`` does (candidate pairs within ``max_difference`` seconds, matched greedily by smallest
  difference, each entry used once). TUM's ground truth is already camera-to-world with OpenCV camera axes;
  only the quaternion order changes (x y z w -> w x y z).
* nerfstudio: ``transforms.json`` with camera-to-world matrices in OpenGL axes (x right, y up, z backwards)
  -> OpenCV (x right, y down, z forward): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. Intrinsics ``fl_x fl_y cx cy
  w h`` (global or per frame; per-frame values must agree). Depth (``depth_file_path``) is read as uint16 in
  ``depth_unit_scale_factor`` metres per unit (nerfstudio's default 1e-3).
* COLMAP: a sparse model (``cameras``, ``images``, ``points3D``, ``.txt`` or ``.bin``; read with pycolmap) and
  its image folder. COLMAP stores world-to-camera poses (``QW QX QY QZ TX TY TZ``); they are inverted, and
  multiplied by ``scale`` (metres per model unit: an SfM model's scale is arbitrary unless it was
  georegistered). COLMAP's pixel centres are at +0.5 (its principal point is measured from the image corner),
  so ``cx, cy`` lose 0.5. Only undistorted models (PINHOLE, SIMPLE_PINHOLE, one camera) are accepted: run
  ``colmap image_undistorter`` first. There is no depth; each frame gets a sparse depth map instead, the
  camera-frame depth of every 3D point the image observes at the pixel where it observes it, and
  ``intrinsics.json`` says ``"depth": "sparse"``. Frustum overlaps for mining are then the fraction of image
  a's observed points that project inside image b (the depth formula evaluated at those points only), which
  is what a dense depth map gives at its sampled pixels, restricted to textured, triangulated places: it ignores
  walls without features and counts a point that is occluded in b as visible.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import jax
import numpy as np

from distillpose_jax import atomic
from distillpose_jax import geometry as G
from distillpose_jax.data.sevenscenes import (
    MAX_TRANSLATION_M,
    DatasetError,
    Intrinsics,
    write_intrinsics,
)

TUM_DEPTH_PER_METRE = 5000.0
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the TUM benchmark's ROS default; fr1/2/3 differ slightly
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def _read_tum_list(path: Path, columns: int) -> list[tuple[float, list[str]]]:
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
            d = np.array([coeffs.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], np.float64)
            self.K = cv2.getOptimalNewCameraMatrix(K, d, (w, h), 0.0)[0]
            self.maps = cv2.initUndistortRectifyMap(K, d, None, self.K, (w, h), cv2.CV_32FC1)

    def __call__(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _write_frame(seq_dir: Path, index: int, color_src: Path, pose: np.ndarray, depth_mm: np.ndarray | None,
                 undistort: Undistorter | None = None) -> None:
    stem = seq_dir / f"frame-{index:06d}"
    img = cv2.imread(str(color_src), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{color_src}: unreadable colour image")
    if undistort is not None:
        atomic.imwrite(str(stem) + ".color.png", undistort(img))
    elif color_src.suffix.lower() == ".png":
        with atomic.atomic_path(str(stem) + ".color.png") as tmp:
            shutil.copyfile(color_src, tmp)
    else:
        atomic.imwrite(str(stem) + ".color.png", img)
    if depth_mm is not None:
        d = depth_mm.copy() if undistort is None else undistort(depth_mm, nearest=True)
        d[d == 0] = 65535
        atomic.imwrite(str(stem) + ".depth.png", d)
    atomic.savetxt(str(stem) + ".pose.txt", pose, fmt="%.12e")


def _write_scene(out: Path, frames: list[tuple[Path, np.ndarray, np.ndarray | None]], intr: Intrinsics,
                 test_every: int, sparse_depth: bool = False, undistort: Undistorter | None = None) -> dict:
    if test_every < 2:
        raise DatasetError(f"--test-every must be >= 2 (every N-th frame becomes a query), got {test_every}")
    if not frames:
        raise DatasetError(f"{out}: no frame to write")
    seqs = {"seq-01": [], "seq-02": []}
    for k, fr in enumerate(frames):
        seqs["seq-02" if k % test_every == test_every - 1 else "seq-01"].append(fr)
    for name, items in seqs.items():
        d = out / name
        d.mkdir(parents=True, exist_ok=True)
        for i, (color, pose, depth) in enumerate(items):
            _write_frame(d, i, color, pose, depth, undistort)
    atomic.write_text(out / "TrainSplit.txt", "sequence1\n")
    atomic.write_text(out / "TestSplit.txt", "sequence2\n")
    write_intrinsics(out, intr, sparse_depth)
    return {"train": len(seqs["seq-01"]), "test": len(seqs["seq-02"])}


def import_tum(src: str | Path, out: str | Path, test_every: int = 10, max_difference: float = 0.02,
               intrinsics: tuple[float, float, float, float] = TUM_DEFAULT_INTRINSICS) -> dict:
    """A TUM RGB-D sequence folder -> ``out`` in the 7-Scenes layout; returns the report."""
    src, out = Path(src), Path(out)
    rgb = _read_tum_list(src / "rgb.txt", 2)
    has_depth = (src / "depth.txt").is_file()  # an RGB-only recording with ground truth is a depth-free scene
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
            pose[:3, :3] = np.asarray(G.quat_to_rotmat(q / np.linalg.norm(q)))
        pose[:3, 3] = (tx, ty, tz)
        color = src / name
        if j is None:
            if not color.is_file():
                raise DatasetError(f"{color}: named in rgb.txt but not found")
            frames.append((color, pose, None))
            continue
        dpath = src / depth[j][1][0]
        for f, what in ((color, "rgb.txt"), (dpath, "depth.txt")):
            if not f.is_file():
                raise DatasetError(f"{f}: named in {what} but not found")
        raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise DatasetError(f"{dpath}: depth must be a 16-bit PNG (TUM: 5000 per metre)")
        mm = np.round(raw.astype(np.float64) * (1000.0 / TUM_DEPTH_PER_METRE)).astype(np.uint16)
        frames.append((color, pose, mm))
    if not frames:
        raise DatasetError(f"{src}: no frame has colour, depth and a ground-truth pose; skipped: {skipped[:3]}")
    h, w = cv2.imread(str(frames[0][0]), cv2.IMREAD_UNCHANGED).shape[:2]
    fx, fy, cx, cy = intrinsics
    counts = _write_scene(out, frames, Intrinsics(fx, fy, cx, cy, w, h), test_every)
    convention = ("TUM ground truth is camera-to-world in OpenCV axes already; quaternion reordered "
                  "(qx qy qz qw -> w x y z), " + ("depth rescaled from 5000/m to millimetres" if has_depth else
                                                  "no depth.txt: a depth-free scene (pairs from poses with an assumed "
                                                  "depth; fine-tuning needs depth)"))
    return {"format": "tum", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
CAMERA_MODELS = ("OPENCV", "OPENCV_FISHEYE")


def import_nerfstudio(src: str | Path, out: str | Path, test_every: int = 10, scale: float = 1.0) -> dict:
    """A nerfstudio dataset (``transforms.json`` + images) -> ``out`` in the 7-Scenes layout; returns the report.

    ``camera_model`` OPENCV (``k1 k2 p1 p2 [k3]``) or OPENCV_FISHEYE (``k1..k4``) with non-zero coefficients:
    the images (and depth) are undistorted into pinhole images by OpenCV and the new intrinsics written.
    ``scale``: metres per unit of the capture's translations (a capture from SfM has an arbitrary scale); depth
    is already in metres through ``depth_unit_scale_factor`` and is not rescaled.
    """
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
    frames, skipped, intr, camera0 = [], [], None, None
    for k, fr in enumerate(entries):
        if not isinstance(fr, dict):
            raise DatasetError(f"{tf}: frame {k} must be a JSON object, got {type(fr).__name__}")
        vals = []
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            v = fr.get(key, meta.get(key))
            if v is None:
                raise DatasetError(f"{tf}: frame {k} lacks fl_x, fl_y, cx, cy, w or h (per frame or global)")
            vals.append(_json_number(v, f"{tf}: frame {k}: {key}"))
        model = fr.get("camera_model", meta.get("camera_model", "OPENCV"))
        if model not in CAMERA_MODELS:
            raise DatasetError(f"{tf}: frame {k} camera_model {model!r} is not one of {', '.join(CAMERA_MODELS)}")
        coeffs = {}
        for key in DISTORTION_KEYS:
            v = fr.get(key, meta.get(key))
            if v is not None:
                coeffs[key] = _json_number(v, f"{tf}: frame {k}: {key}")
        this = Intrinsics(vals[0], vals[1], vals[2], vals[3], int(vals[4]), int(vals[5]))
        camera = (this, model, tuple(sorted(coeffs.items())))
        if intr is not None and camera != camera0:
            raise DatasetError(f"{tf}: frame {k} has other intrinsics or distortion than frame 0 (one camera per scene)")
        camera0 = camera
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
        if not isinstance(fr.get("file_path"), str) or not fr["file_path"]:
            raise DatasetError(f"{tf}: frame {k} has no file_path")
        color = root / fr["file_path"]
        if not color.is_file():  # a capture with absent frames is normal: skipped and listed, not fatal
            skipped.append(f"{fr['file_path']} (frame {k}): image not found")
            continue
        intr = this
        depth = None
        if fr.get("depth_file_path"):
            dpath = root / fr["depth_file_path"]
            raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16:
                raise DatasetError(f"{dpath}: depth must be a 16-bit PNG")
            depth = np.round(raw.astype(np.float64) * depth_scale * 1000.0).astype(np.uint16)
        pose = c2w @ OPENGL_TO_OPENCV
        pose[:3, 3] *= scale
        if np.abs(pose[:3, 3]).max() > MAX_TRANSLATION_M:
            raise DatasetError(f"{tf}: frame {k} translation {pose[:3, 3].tolist()} m is beyond 1e5 m (check --scale)")
        frames.append((color, pose, depth))
    if not frames:
        raise DatasetError(f"{tf}: no frame could be imported; skipped: {skipped[:3]}")
    _, model, coeffs = camera0
    undistort, note = None, ""
    if any(v != 0 for _, v in coeffs):
        undistort = Undistorter(model, intr.K, dict(coeffs), (intr.width, intr.height))
        K = undistort.K
        note = (f"; {model} distortion ({', '.join(f'{k}={v:g}' for k, v in coeffs if v)}) removed by OpenCV: "
                f"pinhole fx={K[0, 0]:.2f} fy={K[1, 1]:.2f} cx={K[0, 2]:.2f} cy={K[1, 2]:.2f}")
        intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), intr.width, intr.height)
    counts = _write_scene(out, frames, intr, test_every, undistort=undistort)
    has_depth = any(d is not None for _, _, d in frames)
    convention = ("camera-to-world OpenGL axes -> OpenCV (c2w @ diag(1, -1, -1, 1))"
                  + ("; depth to millimetres" if has_depth else "; no depth")
                  + (f"; translations x {scale:g} m per unit" if scale != 1.0 else "") + note)
    return {"format": "nerfstudio", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


def _json_number(v, where: str) -> float:
    """A JSON number (not a boolean, string or null), finite: one line naming ``where`` otherwise."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise DatasetError(f"{where} must be a finite number, got {v!r}")
    return float(v)


COLMAP_PINHOLE = {"PINHOLE": lambda p: (p[0], p[1], p[2], p[3]), "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2])}


def import_colmap(src: str | Path, out: str | Path, test_every: int = 10, images: str | Path | None = None,
                  scale: float = 1.0) -> dict:
    """A COLMAP sparse model folder -> ``out`` in the 7-Scenes layout with sparse depth; returns the report.

    ``images``: the image folder the model's image names are relative to (default: ``src/../../images``,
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
    if not (np.isfinite(scale) and scale > 0):
        raise DatasetError(f"--scale must be a positive number of metres per model unit, got {scale}")
    try:
        rec = pycolmap.Reconstruction(str(src))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError on malformed files
        raise DatasetError(f"{src}: pycolmap could not read the model ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    img_dir = Path(images) if images else src.parent.parent / "images"
    if not img_dir.is_dir():
        raise DatasetError(f"{img_dir}: image folder not found (pass --images DIR)")
    cams = {cid: cam for cid, cam in rec.cameras.items()}
    if not cams:
        raise DatasetError(f"{src}: the model has no camera")
    intr = None
    for cid, cam in cams.items():
        if cam.model_name not in COLMAP_PINHOLE:
            raise DatasetError(f"{src}: camera {cid} is {cam.model_name}; only undistorted PINHOLE / SIMPLE_PINHOLE "
                               "models can be imported (run colmap image_undistorter first)")
        fx, fy, cx, cy = (float(v) for v in COLMAP_PINHOLE[cam.model_name](cam.params))
        this = Intrinsics(fx, fy, cx - 0.5, cy - 0.5, int(cam.width), int(cam.height))
        if intr is not None and this != intr:
            raise DatasetError(f"{src}: cameras differ ({intr} vs {this}); one camera per scene")
        intr = this
    points = {pid: np.asarray(p.xyz, np.float64) for pid, p in rec.points3D.items()}
    frames, skipped, n_obs = [], [], []
    for img in sorted(rec.images.values(), key=lambda im: im.name):
        if not img.has_pose:
            skipped.append(f"{img.name}: not registered in the model (no pose)")
            continue
        color = img_dir / img.name
        if not color.is_file():
            raise DatasetError(f"{color}: named in {src / 'images'} but not found in the image folder")
        cw = np.asarray(img.cam_from_world().matrix(), np.float64)  # 3x4 world -> camera
        r_cw, t_cw = cw[:, :3], cw[:, 3]
        pose = np.eye(4)
        pose[:3, :3] = r_cw.T
        pose[:3, 3] = -r_cw.T @ t_cw * scale
        depth = np.zeros((intr.height, intr.width), np.float64)
        obs = [(p2.xy, points[p2.point3D_id]) for p2 in img.points2D if p2.has_point3D() and p2.point3D_id in points]
        for xy, xyz in obs:
            z = (r_cw[2] @ xyz + t_cw[2]) * scale
            u, v = int(np.floor(xy[0])), int(np.floor(xy[1]))  # COLMAP: pixel (u, v) covers [u, u + 1)
            if z > 0 and 0 <= u < intr.width and 0 <= v < intr.height:
                mm = z * 1000.0
                if mm < 65535 and (depth[v, u] == 0 or mm < depth[v, u]):
                    depth[v, u] = mm
        n_obs.append(int(np.count_nonzero(depth)))
        frames.append((color, pose, np.round(depth).astype(np.uint16)))
    if not frames:
        raise DatasetError(f"{src}: no registered image; skipped: {skipped[:3]}")
    counts = _write_scene(out, frames, intr, test_every, sparse_depth=True)
    return {"format": "colmap", "frames": len(frames), **counts, "skipped": skipped,
            "convention": f"COLMAP world-to-camera inverted to camera-to-world, times scale {scale:g} m per unit; "
                          "cx, cy - 0.5 (COLMAP pixel centres at +0.5); sparse depth from the observed 3D points "
                          f"(median {int(np.median(n_obs))} per frame)"}


IMPORTERS = {"tum": import_tum, "nerfstudio": import_nerfstudio, "colmap": import_colmap}
