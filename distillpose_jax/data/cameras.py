"""Cameras of the 7-Scenes layout: ``Intrinsics``, 7-Scenes' own two cameras, and the ``intrinsics.json`` files
(a scene's, with its optional ``"color"``, ``"depth"`` and ``"units"`` entries, and a frame's own).

Every problem with a file raises ``DatasetError`` naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from distillpose_jax import atomic
from distillpose_jax.errors import DatasetError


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
# Kinect's usual 525 px, chosen on fold a of the development recording among 525 / 540 / 555 / 585 px by the share of
# queries PnP puts within 10 cm / 10 deg (93 / 92 / 91 / 81 %, docs/results.md, "How each setting was chosen"). Used where
# colour pixels are rays (the geometric path: lifting, triangulation, the query's PnP); the frustum overlap and
# everything trained reads depth with the depth camera.
SEVEN_SCENES_COLOR_INTRINSICS = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)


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
    except ValueError as e:
        raise DatasetError(f"{path}: not JSON ({e})") from None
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
    for k in ("fx", "fy", "cx", "cy", "width", "height"):  # numbers, not booleans or strings; sizes whole
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise DatasetError(f"{path}: {k} must be a number, got {v!r}")
        if k in ("width", "height") and float(v) != int(v):
            raise DatasetError(f"{path}: {k} must be a whole number of pixels, got {v!r}")
    intr = Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))
    values = (intr.fx, intr.fy, intr.cx, intr.cy)
    if not all(np.isfinite(values)) or intr.fx <= 0 or intr.fy <= 0 or intr.width <= 0 or intr.height <= 0:
        raise DatasetError(f"{path}: fx, fy, width and height must be positive and all values finite, got "
                           f"fx={intr.fx:g} fy={intr.fy:g} cx={intr.cx:g} cy={intr.cy:g} {intr.width}x{intr.height}")
    return intr


def write_intrinsics(scene_dir: str | os.PathLike, intr: Intrinsics, sparse_depth: bool = False, units: str = "m") -> None:
    d = dataclasses.asdict(intr) | ({"depth": "sparse"} if sparse_depth else {}) | ({"units": units} if units != "m" else {})
    atomic.write_json(Path(scene_dir) / "intrinsics.json", d, indent=1)


def write_frame_intrinsics(stem: str | os.PathLike, intr: Intrinsics) -> None:
    """``STEM.intrinsics.json`` (``STEM`` = ``.../seq-XX/frame-XXXXXX``): one frame's own camera."""
    atomic.write_json(f"{stem}.intrinsics.json", dataclasses.asdict(intr), indent=1)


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
