"""COLMAP sparse models (``cameras``, ``images``, ``points3D``, ``.txt`` or ``.bin``; read with pycolmap) -> the
7-Scenes layout.

COLMAP stores world-to-camera poses (``QW QX QY QZ TX TY TZ``); they are inverted, and multiplied by ``scale``
(metres per model unit: an SfM model's scale is arbitrary unless it was georegistered). COLMAP's pixel centres
are at +0.5 (its principal point is measured from the image corner), so ``cx, cy`` lose 0.5. Its distortion
models are undistorted with OpenCV's maps, one per camera; any number of cameras. There is no depth; each frame
gets a sparse depth map instead, the camera-frame depth of every 3D point the image observes at the pixel where
it observes it, and ``intrinsics.json`` says ``"depth": "sparse"``. Frustum overlaps for mining are then the
fraction of image a's observed points that project inside image b (the depth formula evaluated at those points
only), which is what a dense depth map gives at its sampled pixels, restricted to textured, triangulated places:
it ignores walls without features and counts a point that is occluded in b as visible.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distillpose_jax.data.cameras import MAX_DISTORTION
from distillpose_jax.infra.errors import read_text_file
from distillpose_jax.data.importers.scene import SCALE_ARGUMENT, Undistorter, checked_scale, decodable, write_scene
from distillpose_jax.data.cameras import Intrinsics
from distillpose_jax.data.sevenscenes import DatasetError

ARGUMENTS = [("--images", {"help": "the image folder (default: MODEL/../images where it exists, as beside an "
                                   "undistorted dense/sparse, else MODEL/../../images)"}),
             SCALE_ARGUMENT]


def options(args) -> dict:
    return {"images": args.images, "scale": args.scale}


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
    try:
        und = Undistorter(model, K, coeffs, (w, h))
        und.K  # noqa: B018 - the undistortion checked here, where the model is named
    except DatasetError as e:
        raise DatasetError(f"{src}: camera {cid} ({name}): {e}") from None
    return Intrinsics(float(und.K[0, 0]), float(und.K[1, 1]), float(und.K[0, 2]), float(und.K[1, 2]), w, h), und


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


def check_text_quaternions(path: Path) -> None:
    """A text model's image lines (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, each followed by its points'
    line): a quaternion of zero or non-finite length is no rotation, refused naming the image (COLMAP's reader
    normalises quaternions, and ``0 0 0 0`` came out as the identity)."""
    lines = [ln for ln in read_text_file(path).splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    for line in lines[::2]:
        parts = line.split()
        try:
            q = np.array([float(v) for v in parts[1:5]])
        except ValueError:
            continue  # pycolmap's own reader says what is wrong with such a line
        if len(q) == 4 and not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6):
            name = parts[9] if len(parts) > 9 else f"id {parts[0]}"
            raise DatasetError(f"{path}: image {name} has quaternion {' '.join(parts[1:5])}, which is no rotation")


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
    scale, known_scale = checked_scale(scale)  # an SfM model's scale is arbitrary unless the user gives it
    rec = _read_model(src, pycolmap)
    img_dir = Path(images) if images else default_colmap_images(src)
    if not img_dir.is_dir():
        raise DatasetError(f"{img_dir}: image folder not found (pass --images DIR)")
    cams = {cid: cam for cid, cam in rec.cameras.items()}
    if not cams:
        raise DatasetError(f"{src}: the model has no camera")
    # camera id -> (pinhole Intrinsics, Undistorter or None): COLMAP often has one camera per image
    cameras = {cid: _colmap_camera(cid, cam, src) for cid, cam in cams.items()}
    distorted = _model_note(cams, cameras)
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
        pose, depth = _frame_pose_and_depth(img, points, intr, scale, src)
        n_obs.append(int(np.count_nonzero(depth)))
        frames.append((color, pose, np.round(depth).astype(np.uint16), img.camera_id))
    if not frames:
        raise DatasetError(f"{src}: no registered image; skipped: {skipped[:3]}")
    frames = decodable(frames, skipped, src, {cid: (cam.width, cam.height) for cid, cam in cams.items()})
    counts = write_scene(out, frames, cameras, test_every, sparse_depth=True, units="m" if known_scale else "units",
                         depth_undistorted=True, source_root=img_dir)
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


def _frame_pose_and_depth(img, points: dict, intr, scale: float, src: Path) -> tuple[np.ndarray, np.ndarray]:
    """(camera-to-world 4x4 in metres or units, sparse depth in mm (H, W) float): the image's pose inverted and its
    observed points projected by the output camera (exact for undistorted and distorted models alike), the nearest
    point kept where two land on one pixel."""
    cw = np.asarray(img.cam_from_world().matrix(), np.float64)  # 3x4 world -> camera
    if not np.all(np.isfinite(cw)) or abs(np.linalg.det(cw[:, :3]) - 1.0) > 1e-3:
        raise DatasetError(f"{src}: image {img.name}'s rotation is not a rotation (det {np.linalg.det(cw[:, :3]):.4g}; "
                           "a quaternion that is not unit?)")
    r_cw, t_cw = cw[:, :3], cw[:, 3]
    pose = np.eye(4)
    pose[:3, :3] = r_cw.T
    pose[:3, 3] = -r_cw.T @ t_cw * scale
    depth = np.zeros((intr.height, intr.width), np.float64)
    for xyz in (points[p2.point3D_id] for p2 in img.points2D if p2.has_point3D() and p2.point3D_id in points):
        x_cam = r_cw @ xyz + t_cw
        if x_cam[2] <= 0:
            continue
        u = int(np.floor(intr.fx * x_cam[0] / x_cam[2] + intr.cx + 0.5))  # OpenCV pixel u covers [u - 0.5, u + 0.5)
        v = int(np.floor(intr.fy * x_cam[1] / x_cam[2] + intr.cy + 0.5))
        if 0 <= u < intr.width and 0 <= v < intr.height:
            mm = x_cam[2] * scale * 1000.0
            if mm < 65535 and (depth[v, u] == 0 or mm < depth[v, u]):
                depth[v, u] = mm
    return pose, depth


def _model_note(cams: dict, cameras: dict) -> list[str]:
    """The report's words on each distorted camera and the pinhole it became."""
    return [f"camera {cid} {cam.model_name} ({', '.join(f'{v:.4g}' for v in cam.params[3:])}) "
            f"-> pinhole fx={cameras[cid][0].fx:.2f} fy={cameras[cid][0].fy:.2f}"
            for cid, cam in cams.items() if cameras[cid][1] is not None]


def _read_model(src: Path, pycolmap):
    """The model folder read by pycolmap, after the checks that name what is wrong with it."""
    if not src.is_dir():
        raise DatasetError(f"{src}: not a folder (a COLMAP model folder has cameras, images and points3D .txt or .bin)")
    found = [n for n in ("cameras", "images", "points3D") if (src / f"{n}.bin").is_file() or (src / f"{n}.txt").is_file()]
    if len(found) < 3:
        missing = sorted({"cameras", "images", "points3D"} - set(found))
        raise DatasetError(f"{src}: {', '.join(m + '.bin/.txt' for m in missing)} not found (a COLMAP sparse model)")
    if (src / "images.txt").is_file():
        check_text_quaternions(src / "images.txt")
    try:
        return pycolmap.Reconstruction(str(src))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError on malformed files
        raise DatasetError(f"{src}: pycolmap could not read the model ({type(e).__name__}: {str(e).splitlines()[0]})") from None
