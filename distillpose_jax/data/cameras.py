"""Cameras of the 7-Scenes layout: ``Intrinsics``, 7-Scenes' own two cameras, and the ``intrinsics.json`` files
(a scene's, with its optional ``"color"``, ``"depth"`` and ``"units"`` entries, and a frame's own).

Every problem with a file raises ``DatasetError`` naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

import cv2
import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.infra.errors import DatasetError


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], np.float64)

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.width, self.height)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))


# The 7-Scenes depth camera: fx = fy = 585, cx = 320, cy = 240 at 640x480 (the one place these numbers live).
SEVEN_SCENES_INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
# The 7-Scenes colour camera, which 7-Scenes does not ship (its colour and depth images are not registered): the
# Kinect's usual 525 px, chosen among 525-585 px by PnP's accuracy (docs/history.md, "How each setting was chosen"). Used where
# colour pixels are rays (the geometric path: lifting, triangulation, the query's PnP); the frustum overlap and
# everything trained reads depth with the depth camera.
SEVEN_SCENES_COLOR_INTRINSICS = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)


# A capture camera's lens models (OpenCV's): radial-tangential and equidistant fisheye, with their coefficients.
LENS_MODELS = {"OPENCV": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "OPENCV_FISHEYE": ("k1", "k2", "k3", "k4")}
MAX_DISTORTION = 1.0  # |k| beyond this is not a lens (k1 = 1e6 gave a focal of 6.8e7 after undistortion)
# The pinhole camera undistortion gives, against the lens's own focal length: beyond these the coefficients are
# not a lens (the map would shrink the image to a dot or blow up a corner).
PINHOLE_FOCAL_RANGE = (0.2, 5.0)


@dataclasses.dataclass(frozen=True)
class CaptureCamera:
    """The camera a capture's photos were taken with, before the import undistorted them: its lens ``model``
    (``LENS_MODELS``), its own intrinsics ``raw`` and its distortion ``coeffs`` ((name, value) pairs). ``pinhole``
    is the camera of the undistorted images (OpenCV's new camera matrix: every output pixel sees the scene, no
    black border; same size); calling it undistorts an image (colour bilinearly, depth with ``nearest``: an
    interpolated depth across an edge would invent surfaces). Recorded in a scene's ``intrinsics.json`` as
    ``"capture"`` and in a geometric database, so that a query photo taken with the same camera, as taken, is
    undistorted the same way before PnP."""

    model: str
    raw: Intrinsics
    coeffs: tuple = ()

    def __post_init__(self):
        where = f"{self.model} camera"
        if self.model not in LENS_MODELS:
            raise DatasetError(f"{where}: lens model must be one of {', '.join(LENS_MODELS)}")
        bad = {k: v for k, v in self.coeffs if k not in LENS_MODELS[self.model] or not np.isfinite(v) or abs(v) > MAX_DISTORTION}
        if bad:
            raise DatasetError(f"{where}: distortion {', '.join(f'{k}={v:g}' for k, v in bad.items())} is not a lens this "
                               f"project can undistort (coefficients {', '.join(LENS_MODELS[self.model])}, each within "
                               f"|{MAX_DISTORTION:g}|)")

    @property
    def distortion(self) -> np.ndarray:
        c = dict(self.coeffs)
        return np.array([c.get(k, 0.0) for k in LENS_MODELS[self.model]], np.float64)

    @functools.cached_property
    def K(self) -> np.ndarray:
        """The pinhole matrix of the undistorted images."""
        w, h = self.raw.image_size
        if self.model == "OPENCV_FISHEYE":
            K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(self.raw.K, self.distortion, (w, h), np.eye(3),
                                                                       balance=0.0)
        else:
            K = cv2.getOptimalNewCameraMatrix(self.raw.K, self.distortion, (w, h), 0.0)[0]
        ratio = min(K[0, 0] / self.raw.fx, K[1, 1] / self.raw.fy) if np.all(np.isfinite(K)) else np.nan
        if not (PINHOLE_FOCAL_RANGE[0] <= ratio and max(K[0, 0] / self.raw.fx, K[1, 1] / self.raw.fy) <= PINHOLE_FOCAL_RANGE[1]):
            raise DatasetError(f"{self.model} camera {self.describe()}: undistortion gives a pinhole focal length of "
                               f"{K[0, 0]:.4g} px from {self.raw.fx:.4g} px: not a lens this project can undistort")
        return K

    @property
    def pinhole(self) -> Intrinsics:
        K = self.K
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), self.raw.width, self.raw.height)

    @functools.cached_property
    def maps(self):
        w, h = self.raw.image_size
        if self.model == "OPENCV_FISHEYE":
            return cv2.fisheye.initUndistortRectifyMap(self.raw.K, self.distortion, np.eye(3), self.K, (w, h), cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(self.raw.K, self.distortion, None, self.K, (w, h), cv2.CV_32FC1)

    def __call__(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        if img.shape[:2] != (self.raw.height, self.raw.width):
            raise DatasetError(f"image is {img.shape[1]}x{img.shape[0]}, the {self.model} camera "
                               f"{self.raw.width}x{self.raw.height}")
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def scaled(self, width: int, height: int) -> "CaptureCamera":
        """The same lens at another image size (a photo at full resolution of a capture imported smaller): the
        coefficients act on normalised coordinates, so only the intrinsics scale."""
        if (width, height) == self.raw.image_size:
            return self
        return CaptureCamera(self.model, self.raw.scaled(width, height), self.coeffs)

    def describe(self) -> str:
        """'OPENCV (k1=0.0578, k2=-0.0372, ...)': the lens, as a line names it."""
        return f"{self.model} ({', '.join(f'{k}={v:.4g}' for k, v in self.coeffs if v) or 'no distortion'})"

    def to_dict(self) -> dict:
        return {"model": self.model, **dataclasses.asdict(self.raw), "coeffs": dict(self.coeffs)}

    @classmethod
    def from_dict(cls, d, where: str) -> "CaptureCamera":
        """A ``to_dict`` record, checked: one line naming ``where`` for a bad one."""
        if not isinstance(d, dict) or not isinstance(d.get("coeffs"), dict) or d.get("model") not in LENS_MODELS:
            raise DatasetError(f"{where}: a capture camera is {{\"model\": {' or '.join(map(repr, LENS_MODELS))}, fx, fy, "
                               "cx, cy, width, height, \"coeffs\": {name: value}}")
        raw = intrinsics_from_dict({k: v for k, v in d.items() if k not in ("model", "coeffs")}, where)
        coeffs = d["coeffs"]
        if not all(isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool) for k, v in coeffs.items()):
            raise DatasetError(f"{where}: capture camera coeffs must map names to numbers, got {coeffs!r}")
        try:
            cam = cls(d["model"], raw, tuple(sorted((k, float(v)) for k, v in coeffs.items())))
            cam.K  # noqa: B018 - checks the undistortion here, where the file is named
        except DatasetError as e:
            raise DatasetError(f"{where}: {e}") from None
        return cam


MAX_PIXELS = 1e6  # no camera's focal length, centre or size reaches a million pixels


def read_intrinsics(scene_dir: str | os.PathLike, default: Intrinsics | None = None) -> Intrinsics:
    """The scene's ``intrinsics.json``, or ``default`` (the 7-Scenes camera) where it has none."""
    path = Path(scene_dir) / "intrinsics.json"
    if not path.is_file():
        return default or SEVEN_SCENES_INTRINSICS
    return read_intrinsics_file(path)


def read_color_intrinsics(scene_dir: str | os.PathLike) -> Intrinsics | None:
    """The scene's colour camera where it is not its depth camera: ``intrinsics.json``'s ``"color"`` entry, the
    7-Scenes colour camera for a folder without ``intrinsics.json``; None (one camera) otherwise."""
    path = Path(scene_dir) / "intrinsics.json"
    if not path.is_file():
        return SEVEN_SCENES_COLOR_INTRINSICS
    d = json.loads(path.read_text())  # read_intrinsics_file has checked it is JSON
    if not isinstance(d, dict) or "color" not in d:
        return None
    return intrinsics_from_dict(d["color"], f"{path}: \"color\"")


def read_intrinsics_file(path: str | os.PathLike) -> Intrinsics:
    """One intrinsics JSON (a scene's or a frame's), checked field by field; the error names the file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (ValueError, RecursionError) as e:
        raise DatasetError(f"{path}: not JSON ({str(e) or type(e).__name__})") from None
    return intrinsics_from_dict(d, str(path))


def read_camera_file(path: str | os.PathLike) -> Intrinsics | CaptureCamera:
    """A query camera's JSON (``--intrinsics``): fx, fy, cx, cy, width, height, and, for a photo as a lens took it,
    ``"model"`` (``LENS_MODELS``) and ``"coeffs"`` ({"k1": ..}): then a ``CaptureCamera``, which undistorts it."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (ValueError, RecursionError) as e:
        raise DatasetError(f"{path}: not JSON ({str(e) or type(e).__name__})") from None
    if isinstance(d, dict) and ("coeffs" in d or "model" in d):
        return CaptureCamera.from_dict(d, str(path))
    return intrinsics_from_dict(d, str(path))


def image_intrinsics(image_path: str | os.PathLike) -> Intrinsics | None:
    """An image's own camera: ``STEM.intrinsics.json`` beside ``STEM.color.png`` / ``.color.jpg`` (a capture's
    per-frame camera) or beside ``STEM.EXT``, else None (the database's camera)."""
    name = str(image_path)
    stem = next((name[: -len(ext)] for ext in (".color.png", ".color.jpg") if name.endswith(ext)),
                str(Path(name).with_suffix("")))
    own = Path(stem + ".intrinsics.json")
    return read_intrinsics_file(own) if own.is_file() else None


def intrinsics_from_dict(d, path: str) -> Intrinsics:
    """fx, fy, cx, cy, width, height of a JSON object, checked field by field; ``path`` names where it is."""
    if not isinstance(d, dict):
        raise DatasetError(f"{path}: expected a JSON object with fx, fy, cx, cy, width, height")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
    if missing:
        raise DatasetError(f"{path}: expected JSON with fx, fy, cx, cy, width, height (missing {', '.join(missing)})")
    for k in ("fx", "fy", "cx", "cy", "width", "height"):  # finite numbers, not booleans or strings; sizes whole
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise DatasetError(f"{path}: {k} must be a number, got {v!r}")
        if not np.isfinite(float(v)) or abs(float(v)) > MAX_PIXELS:
            raise DatasetError(f"{path}: {k} must be a finite number of pixels within {MAX_PIXELS:g}, got {v!r}")
        if k in ("width", "height") and float(v) != int(v):
            raise DatasetError(f"{path}: {k} must be a whole number of pixels, got {v!r}")
    intr = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
    values = (intr.fx, intr.fy, intr.cx, intr.cy)
    if not all(np.isfinite(values)) or intr.fx <= 0 or intr.fy <= 0 or intr.width <= 0 or intr.height <= 0:
        raise DatasetError(f"{path}: fx, fy, width and height must be positive and all values finite, got "
                           f"fx={intr.fx:g} fy={intr.fy:g} cx={intr.cx:g} cy={intr.cy:g} {intr.width}x{intr.height}")
    if not (0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise DatasetError(f"{path}: the principal point ({intr.cx:g}, {intr.cy:g}) lies outside the {intr.width}x"
                           f"{intr.height} image (cx in [0, width], cy in [0, height])")
    return intr


def write_intrinsics(scene_dir: str | os.PathLike, intr: Intrinsics, sparse_depth: bool = False, units: str = "m",
                     capture: CaptureCamera | None = None) -> None:
    """A scene's ``intrinsics.json``; ``capture``: the camera its photos were taken with, where the import
    undistorted them (``"capture"``)."""
    d = dataclasses.asdict(intr) | ({"depth": "sparse"} if sparse_depth else {}) | ({"units": units} if units != "m" else {})
    atomic.write_json(Path(scene_dir) / "intrinsics.json", d | ({"capture": capture.to_dict()} if capture else {}), indent=1)


def write_frame_intrinsics(stem: str | os.PathLike, intr: Intrinsics, capture: CaptureCamera | None = None) -> None:
    """``STEM.intrinsics.json`` (``STEM`` = ``.../seq-XX/frame-XXXXXX``): one frame's own camera."""
    atomic.write_json(f"{stem}.intrinsics.json", dataclasses.asdict(intr) | ({"capture": capture.to_dict()} if capture else {}),
                      indent=1)


def read_capture_camera(path: str | os.PathLike) -> CaptureCamera | None:
    """An intrinsics JSON's ``"capture"`` entry (the camera before undistortion), or None where it has none."""
    path = Path(path)
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    if not isinstance(d, dict) or "capture" not in d:
        return None
    return CaptureCamera.from_dict(d["capture"], f"{path}: \"capture\"")


def read_units(scene_dir: str | os.PathLike) -> str:
    """``intrinsics.json``'s ``"units"``: "m" (default) or "units" (a capture of unknown scale)."""
    path = Path(scene_dir) / "intrinsics.json"
    if not path.is_file():
        return "m"
    units = json.loads(path.read_text()).get("units", "m")
    if units not in ("m", "units"):
        raise DatasetError(f"{path}: \"units\" must be \"m\" or \"units\" (unknown scale), got {units!r}")
    return units


def read_depth_kind(scene_dir: str | os.PathLike) -> bool:
    """Whether ``intrinsics.json`` marks the scene's depth as sparse (``"depth": "sparse"``)."""
    path = Path(scene_dir) / "intrinsics.json"
    if not path.is_file():
        return False
    kind = json.loads(path.read_text()).get("depth", "dense")
    if kind not in ("dense", "sparse"):
        raise DatasetError(f"{path}: \"depth\" must be \"dense\" or \"sparse\", got {kind!r}")
    return kind == "sparse"
