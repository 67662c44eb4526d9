"""Localized poses in the files other tools read: a TUM trajectory and a COLMAP text model.

``write_tum``: one line ``timestamp tx ty tz qx qy qz qw`` a pose (camera-to-world, TUM RGB-D's ``groundtruth.txt``
format, read by its ``evaluate_ate.py`` / ``evaluate_rpe.py`` and by evo), the timestamp an image's own name where it
is a number (as TUM names its frames), else its place in the list. ``write_colmap``: ``cameras.txt``, ``images.txt``
(world-to-camera, COLMAP's convention) and an empty ``points3D.txt``, which COLMAP's GUI imports (File > Import
model, the images' folder as given) and pycolmap reads. No JAX: the ONNX Runtime script may use it too.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.data.cameras import CaptureCamera, Intrinsics
from distillpose_jax.poses import quaternion_of_rotation_vector, rotation_of_quaternion


@dataclasses.dataclass(frozen=True)
class PoseRow:
    """One localized image: its path as given, camera-to-world (t, q (w, x, y, z)), and the camera of the image as
    it is on disk (``Intrinsics``, or a distorted ``CaptureCamera``) at its size."""

    image: str
    t: np.ndarray
    q: np.ndarray
    camera: Intrinsics | CaptureCamera


def timestamp(image: str, i: int) -> str:
    """An image's TUM timestamp: its file name's stem where that is a number (``1305031102.175304.png``), else i."""
    stem = Path(image).name.rsplit(".", 1)[0]
    try:
        float(stem)
        return stem
    except ValueError:
        return str(i)


def tum_lines(rows: list[PoseRow]) -> list[str]:
    out = ["# timestamp tx ty tz qx qy qz qw (camera-to-world; distillpose_jax bin/localize)"]
    for i, r in enumerate(rows):
        t, q = np.asarray(r.t, np.float64), np.asarray(r.q, np.float64)
        out.append(" ".join([timestamp(r.image, i)] + [f"{v:.9f}" for v in (*t, q[1], q[2], q[3], q[0])]))
    return out


def write_tum(path: str | Path, rows: list[PoseRow], notes: list[str] = ()) -> None:
    """The TUM trajectory of ``rows``; ``notes``: comment lines (the images not localized, say)."""
    atomic.write_text(path, "\n".join(tum_lines(rows) + [f"# {n}" for n in notes]) + "\n")


def colmap_camera(camera: Intrinsics | CaptureCamera) -> tuple[str, int, int, list[float]]:
    """(model, width, height, params) of a camera in COLMAP's terms (its pixel centres at +0.5)."""
    if isinstance(camera, CaptureCamera):
        r, c = camera.raw, dict(camera.coeffs)
        base = [r.fx, r.fy, r.cx + 0.5, r.cy + 0.5]
        if camera.model == "OPENCV_FISHEYE":
            return "OPENCV_FISHEYE", r.width, r.height, base + [c.get(k, 0.0) for k in ("k1", "k2", "k3", "k4")]
        if any(c.get(k, 0.0) for k in ("k3", "k4", "k5", "k6")):
            return "FULL_OPENCV", r.width, r.height, base + [c.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")]
        return "OPENCV", r.width, r.height, base + [c.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")]
    return "PINHOLE", camera.width, camera.height, [camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5]


def colmap_texts(rows: list[PoseRow]) -> dict[str, str]:
    """The three files of a COLMAP text model of ``rows`` (one camera per distinct camera), by name."""
    cameras: dict = {}
    images = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME (world-to-camera), then an empty line of 2-D points"]
    for i, r in enumerate(rows, 1):
        model, w, h, params = colmap_camera(r.camera)
        cam = (model, w, h, tuple(params))
        cid = cameras.setdefault(cam, len(cameras) + 1)
        r_cw = rotation_of_quaternion(r.q).T
        t_cw = -r_cw @ np.asarray(r.t, np.float64)
        q = quaternion_of_rotation_vector(cv2.Rodrigues(r_cw)[0][:, 0])
        images += [" ".join([str(i)] + [f"{v:.12g}" for v in (*q, *t_cw)] + [str(cid), r.image]), ""]
    cams = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"] + [
        " ".join([str(cid), model, str(w), str(h)] + [f"{v:.12g}" for v in params])
        for (model, w, h, params), cid in ((k, v) for k, v in cameras.items())]
    return {"cameras.txt": "\n".join(cams) + "\n", "images.txt": "\n".join(images) + "\n",
            "points3D.txt": "# POINT3D_ID X Y Z R G B ERROR TRACK[] (none: poses only)\n"}


def write_colmap(folder: Path, rows: list[PoseRow]) -> None:
    """``colmap_texts`` into ``folder`` (a command builds it beside its destination and renames it whole)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in colmap_texts(rows).items():
        atomic.write_text(folder / name, text)
