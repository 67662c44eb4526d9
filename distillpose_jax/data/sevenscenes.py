"""Reader for datasets in the Microsoft 7-Scenes layout.

Layout (per scene folder)::

    scene/TrainSplit.txt              lines like "sequence1" -> seq-01
    scene/TestSplit.txt
    scene/seq-XX/frame-XXXXXX.color.png   RGB (or .color.jpg, as a capture's JPEGs are imported)
    scene/seq-XX/frame-XXXXXX.depth.png   uint16 millimetres, 0 and 65535 invalid
    scene/seq-XX/frame-XXXXXX.pose.txt    4x4 camera-to-world, metres
    scene/intrinsics.json             optional: {"fx","fy","cx","cy","width","height"[, "depth": "sparse"][, "color": {...}]}
    scene/seq-XX/frame-XXXXXX.intrinsics.json   optional, per frame: the same fields (one camera per image,
                                      as COLMAP and nerfstudio captures have); overrides the scene's for that frame
    scene/sources.json                optional: which file of the capture became which frame (bin/import-scene)

``"color"`` (the same six fields) is the colour camera where it is not the depth camera's (a depth map not
registered to its colour image, as in 7-Scenes); without it the two are one camera, as an importer writes them.
``"capture"`` is the camera the photos were taken with where the import undistorted them (its lens model and
coefficients, ``cameras.CaptureCamera``): a query photo of that camera is undistorted alike.
``"depth": "sparse"`` marks depth maps that hold values only at a few pixels (the observed 3D points of a
COLMAP model, written by ``bin/import-scene --from colmap``); mining then pools each sampling cell instead
of reading one pixel of it.

Every problem with the files raises ``DatasetError`` naming the file and the
problem, never a bare OpenCV or numpy traceback.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.data.cameras import (  # noqa: F401 (the layout's cameras, named here too)
    SEVEN_SCENES_COLOR_INTRINSICS,
    SEVEN_SCENES_INTRINSICS,
    CaptureCamera,
    Intrinsics,
    read_camera_file,
    read_capture_camera,
    image_intrinsics,
    intrinsics_from_dict,
    read_color_intrinsics,
    read_depth_kind,
    read_intrinsics,
    read_intrinsics_file,
    read_units,
    write_frame_intrinsics,
    write_intrinsics,
)
from distillpose_jax.infra.errors import DatasetError, read_text_file  # noqa: F401 (data.DatasetError)

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
DEPTH_INVALID = (0, 65535)
ROTATION_TOLERANCE = 1e-2
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg)$")





@dataclasses.dataclass(frozen=True)
class Frame:
    """One posed RGB-D frame. ``pose`` is 4x4 camera-to-world; ``t``, ``q`` derived from it."""

    scene: str
    sequence: str  # "seq-01"
    index: int
    color_path: str
    depth_path: str | None
    pose: np.ndarray
    t: np.ndarray
    q: np.ndarray
    intrinsics: Intrinsics | None = None  # this frame's own camera (frame-XXXXXX.intrinsics.json); None = the scene's

    @property
    def name(self) -> str:
        """NN-Net style path relative to the scene folder: ``/seq-01/frame-000000.color.png`` (``.color.jpg`` for
        a JPEG frame)."""
        ext = "jpg" if self.color_path.endswith(".jpg") else "png"
        return f"/{self.sequence}/frame-{self.index:06d}.color.{ext}"


@dataclasses.dataclass
class Scene:
    name: str
    root: str
    intrinsics: Intrinsics
    train: list[Frame]
    test: list[Frame]
    sparse_depth: bool = False  # depth only at the observed points of a sparse model (intrinsics.json "depth")
    # The colour camera where it is not ``intrinsics`` (the depth camera): 7-Scenes' 525 px, or intrinsics.json "color".
    color_intrinsics: Intrinsics | None = None
    # The poses' unit: "m", or "units" where the capture's scale is unknown (intrinsics.json "units": an SfM model
    # imported without --scale); errors are then reported in the capture's own units, never as metres.
    units: str = "m"
    # No intrinsics.json: the 7-Scenes layout with its own cameras (the paper's figures apply to its scenes).
    seven_scenes_layout: bool = True
    # The camera the capture's photos were taken with, where the import undistorted them (intrinsics.json "capture").
    capture_camera: CaptureCamera | None = None
    # Frame name -> the capture's file it was imported from (sources.json); {} where the scene has no record.
    sources: dict = dataclasses.field(default_factory=dict)

    def frames(self, split: str) -> list[Frame]:
        if split not in SPLIT_FILES:
            raise ValueError(f"split must be one of {tuple(SPLIT_FILES)}, got {split!r}")
        return self.train if split == "train" else self.test

    def by_name(self) -> dict[str, Frame]:
        return {f.name: f for f in self.train + self.test}

    def frame_intrinsics(self, frame: Frame) -> Intrinsics:
        """The frame's own camera where it has one, else the scene's."""
        return frame.intrinsics or self.intrinsics

    @property
    def color_camera(self) -> Intrinsics:
        """The scene's colour camera: where colour pixels are rays (a frame's own camera, where it has one, is
        both its colour and its depth camera)."""
        return self.color_intrinsics or self.intrinsics


def poses_to_quats(poses: np.ndarray) -> np.ndarray:
    """Canonical quaternions of a stack of poses, in one batched call. ``geometry`` (JAX) is imported here, not at
    the top: the reader and the geometric path (``pnp.solve``) then run where JAX is not installed, as
    the ONNX Runtime deployment script does."""
    from distillpose_jax import geometry

    return np.asarray(geometry.rotmat_to_quat(np.asarray(poses)[..., :3, :3]), np.float64)


def sequence_dir_name(entry: str) -> str:
    """``sequence1`` -> ``seq-01`` (also accepts ``seq-01`` and plain ``1``)."""
    m = re.fullmatch(r"(?:sequence|seq-?)?0*(\d+)", entry.strip())
    if not m:
        raise ValueError(entry)
    return f"seq-{int(m.group(1)):02d}"


def read_split(path: str | os.PathLike) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: split file not found")
    seqs = []
    for lineno, line in enumerate(read_text_file(path).splitlines(), 1):
        if not line.strip():
            continue
        try:
            seqs.append(sequence_dir_name(line))
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: expected a line like 'sequence1', got {line.strip()!r}") from None
    return seqs


MAX_TRANSLATION_M = 1e5  # 100 km: far beyond any scene this project localizes in


def read_pose(path: str | os.PathLike) -> np.ndarray:
    """Read and validate a 4x4 camera-to-world pose file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: pose file not found")
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        pose = np.array([[float(v) for v in row] for row in rows], np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: pose file is not numeric ({e})") from None
    if pose.shape != (4, 4):
        raise DatasetError(f"{path}: pose must be a 4x4 matrix, got rows of lengths {[len(r) for r in rows]}")
    if not np.all(np.isfinite(pose)):
        raise DatasetError(f"{path}: pose has non-finite values")
    r = pose[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > ROTATION_TOLERANCE or np.linalg.det(r) <= 0:
        raise DatasetError(
            f"{path}: top-left 3x3 is not a rotation within {ROTATION_TOLERANCE} "
            f"(max |R^T R - I| = {err:.3g}, det = {np.linalg.det(r):.3g})"
        )
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise DatasetError(f"{path}: last row must be 0 0 0 1, got {pose[3].tolist()}")
    if np.abs(pose[:3, 3]).max() > MAX_TRANSLATION_M:  # metres: a scene, not a unit mix-up or garbage
        raise DatasetError(f"{path}: translation {pose[:3, 3].tolist()} is beyond {MAX_TRANSLATION_M:g} m; poses are "
                           "camera-to-world in metres")
    return pose


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    data = np.fromfile(str(path), np.uint8)
    if data.size == 0:
        raise DatasetError(f"{path}: image file is empty")
    img = cv2.imdecode(data, flags)
    if img is None:
        raise DatasetError(f"{path}: unreadable or truncated image")
    return img


def is_layout_frame(path: str | os.PathLike) -> bool:
    """Whether a file is named as a frame of the 7-Scenes layout (``frame-000012.color.png``): an imported frame,
    undistorted already, not a photo as a camera took it."""
    return bool(_FRAME_RE.match(Path(path).name))


def load_color(path: str | os.PathLike) -> np.ndarray:
    """RGB uint8 (H, W, 3)."""
    img = _imread(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def checked_color(frame: Frame, sizes: dict | None) -> np.ndarray:
    """The frame's RGB image, refused (one line naming the file) when its size is not the scene's
    (``sizes``: scene -> (height, width) of its intrinsics): a 1x1, 160x120 or portrait image in a 640x480
    scene would otherwise be squashed to the network size silently."""
    img = load_color(frame.color_path)
    if frame.intrinsics is not None:  # the frame's own camera
        want, whose = (frame.intrinsics.height, frame.intrinsics.width), "its own intrinsics"
    else:
        want, whose = (sizes or {}).get(frame.scene), "the scene's intrinsics"
    if want is not None and img.shape[:2] != tuple(want):
        raise DatasetError(f"{frame.color_path}: colour image is {img.shape[1]}x{img.shape[0]}, {whose} "
                           f"say {want[1]}x{want[0]}")
    return img


def load_depth(path: str | os.PathLike) -> np.ndarray:
    """Depth in metres, float32 (H, W); invalid pixels (0 and 65535 in the file) are 0."""
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DatasetError(f"{path}: depth must be single-channel uint16 millimetres, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / 1000.0
    depth[np.isin(raw, DEPTH_INVALID)] = 0.0
    return depth


def load_sequence(scene_dir: str | os.PathLike, scene: str, sequence: str) -> list[Frame]:
    seq_dir = Path(scene_dir) / sequence
    if not seq_dir.is_dir():
        raise DatasetError(f"{seq_dir}: sequence listed in the split file but the folder is missing")
    listing = set(os.listdir(seq_dir))
    ext = {}
    for n in sorted(listing):
        if m := _FRAME_RE.match(n):
            i = int(m.group(1))
            if i in ext:
                raise DatasetError(f"{seq_dir / n}: frame {i} has both a .color.png and a .color.jpg; keep one")
            ext[i] = m.group(2)
    indices = sorted(ext)
    if not indices:
        raise DatasetError(f"{seq_dir}: no frame-XXXXXX.color.png (or .color.jpg) files")
    stems = [seq_dir / f"frame-{i:06d}" for i in indices]
    poses = np.stack([read_pose(f"{stem}.pose.txt") for stem in stems])
    quats = poses_to_quats(poses)
    frames = []
    for i, stem, pose, q in zip(indices, stems, poses, quats):
        depth = f"{stem}.depth.png"
        own = f"frame-{i:06d}.intrinsics.json"
        frames.append(
            Frame(
                scene=scene,
                sequence=sequence,
                index=i,
                color_path=f"{stem}.color.{ext[i]}",
                depth_path=depth if os.path.isfile(depth) else None,
                pose=pose,
                t=pose[:3, 3].copy(),
                q=q,
                intrinsics=read_intrinsics_file(seq_dir / own) if own in listing else None,
            )
        )
    return frames


def load_scene(root: str | os.PathLike, scene: str, intrinsics: Intrinsics | None = None) -> Scene:
    """Load one scene folder ``root/scene`` (both splits)."""
    scene_dir = Path(root) / scene
    if not scene_dir.is_dir():
        raise DatasetError(f"{scene_dir}: scene folder not found")
    intr = intrinsics or read_intrinsics(scene_dir)
    color = None if intrinsics else read_color_intrinsics(scene_dir)
    splits = {}
    for split, fname in SPLIT_FILES.items():
        splits[split] = [f for seq in read_split(scene_dir / fname) for f in load_sequence(scene_dir, scene, seq)]
    return Scene(name=scene, root=str(scene_dir), intrinsics=intr, train=splits["train"], test=splits["test"],
                 sparse_depth=read_depth_kind(scene_dir), color_intrinsics=color, units=read_units(scene_dir),
                 seven_scenes_layout=not (scene_dir / "intrinsics.json").is_file(),
                 capture_camera=None if intrinsics else read_capture_camera(scene_dir / "intrinsics.json"),
                 sources=read_sources(scene_dir))


SOURCES_FORMAT = "distillpose-sources-v1"


def write_sources(scene_dir: str | os.PathLike, frames: dict[str, str], root: str | os.PathLike | None) -> None:
    """``sources.json``: frame name -> the capture's file it came from, and the capture's folder."""
    atomic.write_json(Path(scene_dir) / "sources.json", {"format": SOURCES_FORMAT, "root": None if root is None else
                      str(Path(root).resolve()), "frames": frames}, indent=1)


def read_sources(scene_dir: str | os.PathLike) -> dict[str, str]:
    """``sources.json``'s frames (frame name -> source file), checked; {} where the scene has none."""
    path = Path(scene_dir) / "sources.json"
    if not path.is_file():
        return {}
    try:
        d = json.loads(path.read_text())
    except ValueError as e:
        raise DatasetError(f"{path}: not JSON ({e})") from None
    if not isinstance(d, dict) or d.get("format") != SOURCES_FORMAT or not isinstance(d.get("frames"), dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in d["frames"].items()):
        raise DatasetError(f"{path}: expected {{\"format\": \"{SOURCES_FORMAT}\", \"frames\": {{frame name: source file}}}}")
    return d["frames"]


def list_scenes(root: str | os.PathLike) -> list[str]:
    """Scene folders under ``root`` (those holding a TrainSplit.txt), 7-Scenes order first."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder not found")
    names = [p.name for p in root.iterdir() if (p / SPLIT_FILES["train"]).is_file()]
    for p in sorted(root.iterdir()):  # a scene-like folder without its split is an error, never silently skipped
        if p.is_dir() and p.name not in names and any(p.glob("seq-*")):
            raise DatasetError(f"{p}: has sequence folders but no {SPLIT_FILES['train']}; add the split files "
                               "or move the folder out of the dataset root")
    if not names:
        if (root / SPLIT_FILES["train"]).is_file():
            raise DatasetError(f"{root}: this is a scene folder, not a dataset root; use the parent folder "
                               f"({root.resolve().parent}) and the scene's name selects it")
        raise DatasetError(f"{root}: no scene folders (subfolders with {SPLIT_FILES['train']}) found")
    return sorted(names, key=lambda n: (SCENES.index(n) if n in SCENES else len(SCENES), n))


def data_fingerprint(scenes: dict[str, "Scene"]) -> str:
    """Hash of the scenes, their train/test frame names, poses and per-frame cameras: what a workdir was
    trained on."""
    h = hashlib.sha1()
    for name in sorted(scenes):
        sc = scenes[name]
        for split, frames in (("train", sc.train), ("test", sc.test)):
            h.update(f"{name}/{split}/{len(frames)}".encode())
            for f in frames:
                h.update(f.name.encode())
                h.update(np.ascontiguousarray(np.round(np.asarray(f.pose, np.float64), 9)).tobytes())
                if f.intrinsics is not None:  # only then: scenes with one camera keep their fingerprints
                    h.update(repr(dataclasses.astuple(f.intrinsics)).encode())
    return h.hexdigest()[:16]


def load_dataset(
    root: str | os.PathLike, scenes: Iterable[str] | None = None, intrinsics: Intrinsics | None = None
) -> dict[str, Scene]:
    """Load several scenes (default: every scene folder under ``root``)."""
    names: Sequence[str] = list(scenes) if scenes else list_scenes(root)
    for n in names:  # a scene is a folder directly under the root, never a path that leaves it
        if not n or n in (".", "..") or "/" in n or "\\" in n:
            raise DatasetError(f"{n}: a scene is the name of a folder directly under {root}, not a path")
    return {n: load_scene(root, n, intrinsics) for n in names}
