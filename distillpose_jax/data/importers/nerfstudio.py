"""nerfstudio datasets (``transforms.json`` + images, instant-ngp's too) -> the 7-Scenes layout.

Camera-to-world matrices in OpenGL axes (x right, y up, z backwards) -> OpenCV (x right, y down, z forward):
``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. Intrinsics ``fl_x fl_y cx cy w h`` (global or per frame), or
instant-ngp's ``camera_angle_x`` alone; OPENCV and OPENCV_FISHEYE distortion removed with OpenCV's maps. Depth
(``depth_file_path``) is read as uint16 in ``depth_unit_scale_factor`` metres per unit (nerfstudio's default 1e-3).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from distillpose_jax.data.importers.scene import SCALE_ARGUMENT, Undistorter, checked_scale, decodable, write_scene
from distillpose_jax.data.cameras import Intrinsics
from distillpose_jax.data.sevenscenes import MAX_TRANSLATION_M, DatasetError
from distillpose_jax.infra.errors import read_text_file

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
ARGUMENTS = [SCALE_ARGUMENT]


def options(args) -> dict:
    return {"scale": args.scale}


DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
CAMERA_MODELS = ("OPENCV", "OPENCV_FISHEYE")


# metres per unit of a depth PNG: from micrometres to decimetres; outside, the depth is not in the layout's range
MIN_DEPTH_UNIT, MAX_DEPTH_UNIT = 1e-6, 0.1


def import_nerfstudio(src: str | Path, out: str | Path, test_every: int | None = None, scale: float | None = None) -> dict:
    """A nerfstudio dataset (``transforms.json`` + images) -> ``out`` in the 7-Scenes layout; returns the report.

    ``camera_model`` OPENCV (``k1 k2 p1 p2 [k3]``) or OPENCV_FISHEYE (``k1..k4``) with non-zero coefficients:
    the images (and depth) are undistorted into pinhole images by OpenCV and the new intrinsics written.
    ``scale``: metres per unit of the capture's translations (a capture from SfM has an arbitrary scale); depth
    is already in metres through ``depth_unit_scale_factor`` and is not rescaled. Without ``scale`` and without
    depth the scene's unit is unknown ("units" in its intrinsics.json: errors are reported in its own units).
    """
    scale, known_scale = checked_scale(scale)
    src, out = Path(src), Path(out)
    tf = src / "transforms.json" if src.is_dir() else src
    root = tf.parent
    meta, depth_scale = _read_transforms(tf)
    entries = meta["frames"]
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
        model, coeffs = _frame_lens(fr, meta, f"{tf}: frame {k}")
        c2w = _frame_pose(fr, f"{tf}: frame {k}")
        key = (this, model, tuple(sorted((c, v) for c, v in coeffs.items() if v != 0)))
        if key not in cameras:  # one undistortion map per distinct camera, not per frame
            cameras[key] = _pinhole(key, f"{tf}: frame {k}")
        depth = None
        if fr.get("depth_file_path"):
            depth = _frame_depth(root / fr["depth_file_path"], this, depth_scale, k)
        pose = c2w @ OPENGL_TO_OPENCV
        pose[:3, 3] *= scale
        if np.abs(pose[:3, 3]).max() > MAX_TRANSLATION_M:
            raise DatasetError(f"{tf}: frame {k} translation {pose[:3, 3].tolist()} m is beyond 1e5 m (check --scale)")
        frames.append((color, pose, depth, key))
    if not frames:
        raise DatasetError(f"{tf}: no frame could be imported; skipped: {skipped[:3]}")
    frames = decodable(frames, skipped, tf, {key: key[0].image_size for key in cameras})
    metric = known_scale or any(d is not None for _, _, d, _ in frames)
    counts = write_scene(out, frames, cameras, test_every, units="m" if metric else "units", source_root=root)
    has_depth = any(d is not None for _, _, d, _ in frames)
    convention = ("camera-to-world OpenGL axes -> OpenCV (c2w @ diag(1, -1, -1, 1))"
                  + ("; depth to millimetres" if has_depth else "; no depth")
                  + (f"; translations x {scale:g} m per unit" if known_scale else
                     "" if metric else "; scale unknown (no --scale, no depth): errors in the capture's units")
                  + _camera_note(cameras, counts))
    return {"format": "nerfstudio", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


def _read_transforms(tf: Path) -> tuple[dict, float]:
    """(transforms.json's object, its metres per depth unit), checked."""
    if not tf.is_file():
        raise DatasetError(f"{tf}: not found (a nerfstudio dataset has transforms.json)")
    try:
        meta = json.loads(read_text_file(tf))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{tf}: not JSON ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise DatasetError(f"{tf}: expected a JSON object with a 'frames' list")
    depth_scale = _json_number(meta.get("depth_unit_scale_factor", 1e-3), f"{tf}: depth_unit_scale_factor")
    if not MIN_DEPTH_UNIT <= depth_scale <= MAX_DEPTH_UNIT:
        raise DatasetError(f"{tf}: depth_unit_scale_factor must be metres per depth unit in [{MIN_DEPTH_UNIT:g}, "
                           f"{MAX_DEPTH_UNIT:g}] (nerfstudio's default 0.001: millimetres), got {depth_scale:g}")
    return meta, depth_scale


def _camera_note(cameras: dict, counts: dict) -> str:
    """The report's words on the lenses removed and the cameras written."""
    distorted = [(model, co, pinhole) for (_, model, co), (pinhole, und) in cameras.items() if und is not None]
    note = "".join(f"; {model} distortion ({', '.join(f'{c}={v:g}' for c, v in co)}) removed by OpenCV: pinhole "
                   f"fx={p.fx:.2f} fy={p.fy:.2f} cx={p.cx:.2f} cy={p.cy:.2f}" for model, co, p in distorted[:3])
    if len(distorted) > 3:
        note += f"; and {len(distorted) - 3} more distorted cameras"
    if counts["frames_with_own_camera"]:
        note += (f"; {counts['cameras']} cameras: {counts['frames_with_own_camera']} frames carry their own "
                 "(frame-XXXXXX.intrinsics.json)")
    return note


def _frame_lens(fr: dict, meta: dict, where: str) -> tuple[str, dict]:
    """(camera model, distortion coefficients) of one frame, its own or the file's."""
    model = fr.get("camera_model", meta.get("camera_model", "OPENCV"))
    if model not in CAMERA_MODELS:
        raise DatasetError(f"{where} camera_model {model!r} is not one of {', '.join(CAMERA_MODELS)}")
    coeffs = {}
    for key in DISTORTION_KEYS:
        v = fr.get(key, meta.get(key))
        if v is not None:
            coeffs[key] = _json_number(v, f"{where}: {key}")
    return model, coeffs


def _frame_pose(fr: dict, where: str) -> np.ndarray:
    """The frame's ``transform_matrix``: a finite 4x4 with a pure rotation (camera-to-world, OpenGL axes)."""
    try:
        c2w = np.asarray(fr.get("transform_matrix"), np.float64)
    except (TypeError, ValueError):
        c2w = np.zeros(0)
    if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
        raise DatasetError(f"{where} transform_matrix must be a finite 4x4 matrix")
    r = c2w[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or abs(np.linalg.det(r) - 1) > 1e-3:
        raise DatasetError(f"{where} transform_matrix's rotation is not orthonormal (scale "
                           f"{np.cbrt(abs(np.linalg.det(r))):.4g}, det {np.linalg.det(r):.4g}): a scaled or "
                           "mirrored pose; export camera-to-world poses with a pure rotation")
    return c2w


def _pinhole(key: tuple, where: str) -> tuple[Intrinsics, Undistorter | None]:
    """(the pinhole camera the frames are written with, the undistortion to it or None) of one distinct camera."""
    this, model, coeffs = key
    if not coeffs:
        return this, None
    try:
        und = Undistorter(model, this.K, dict(coeffs), (this.width, this.height))
    except DatasetError as e:
        raise DatasetError(f"{where}: {e}") from None
    K = und.K
    return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), this.width, this.height), und


def _frame_depth(dpath: Path, this: Intrinsics, depth_scale: float, k: int) -> np.ndarray:
    """A frame's depth PNG as the layout's uint16 millimetres, checked against its camera's size and range."""
    raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise DatasetError(f"{dpath}: depth must be a 16-bit PNG")
    if raw.shape != (this.height, this.width):
        raise DatasetError(f"{dpath}: depth is {raw.shape[1]}x{raw.shape[0]}, frame {k}'s camera is "
                           f"{this.width}x{this.height}")
    mm = np.where(raw > 0, raw.astype(np.float64) * depth_scale * 1000.0, 0.0)
    if mm.max() >= 65535:  # the layout's uint16 millimetres end at 65.5 m: wrapping would write other depths
        raise DatasetError(f"{dpath}: depth reaches {mm.max() / 1000:.4g} m (depth_unit_scale_factor "
                           f"{depth_scale:g}), beyond the 65.5 m that uint16 millimetres hold")
    return np.round(mm).astype(np.uint16)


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
