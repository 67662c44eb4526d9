"""What every importer writes: one scene in the 7-Scenes layout from frames a capture format has read.

``write_scene`` splits the frames into ``seq-01`` (training) and ``seq-02`` (every ``test_every``-th frame in
capture order, the queries), writes each with ``write_frame`` and the scene's ``intrinsics.json`` (the most
common camera; a frame with another gets its own ``frame-XXXXXX.intrinsics.json``). ``Undistorter`` turns a
distorted camera into a pinhole one with OpenCV's maps (nerfstudio's and COLMAP's importers use it);
``decodable`` keeps the frames whose colour image decodes and lists the others as skipped.
"""

from __future__ import annotations

import collections
import shutil
from pathlib import Path

import cv2
import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.data.cameras import CaptureCamera
from distillpose_jax.data.cameras import Intrinsics, write_frame_intrinsics, write_intrinsics
from distillpose_jax.data.sevenscenes import DatasetError, write_sources

# The option of every format whose capture's scale is unknown (nerfstudio, COLMAP): (flag, argparse keywords).
SCALE_ARGUMENT = ("--scale", {"type": float, "help": "metres per unit of the capture's translations (default: unknown, "
                                                     "and errors are reported in the capture's own units)"})


def checked_scale(scale: float | None) -> tuple[float, bool]:
    """(metres per unit of a capture's translations, whether the user gave it): 1.0 and False without ``--scale``
    (the capture's own units); a value that is not a positive finite number is refused."""
    if scale is None:
        return 1.0, False
    if not (np.isfinite(scale) and scale > 0):
        raise DatasetError(f"--scale must be a positive number of metres per unit of the capture, got {scale}")
    return float(scale), True


class Undistorter(CaptureCamera):
    """Maps a distorted camera (OpenCV's radial-tangential ``k1 k2 p1 p2 [k3]``, or its fisheye model ``k1..k4``)
    to a pinhole one with the same size (``data.cameras.CaptureCamera``, which the scene's ``intrinsics.json``
    records as its ``"capture"`` entry, so that a query photo of the same camera is undistorted alike)."""

    def __init__(self, model: str, K: np.ndarray, coeffs: dict, size: tuple[int, int]):
        K = np.asarray(K, np.float64)
        w, h = size
        super().__init__(model, Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h)),
                         tuple(sorted((str(k), float(v)) for k, v in coeffs.items())))


def write_frame(seq_dir: Path, index: int, color_src: Path, pose: np.ndarray, depth_mm: np.ndarray | None,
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
        write_frame_intrinsics(stem, own, capture=undistort)


def frame_name(sequence: str, index: int, color_src: Path) -> str:
    """The name ``write_frame`` gives a frame (``Frame.name``): ``/seq-01/frame-000000.color.jpg``."""
    return f"/{sequence}/frame-{index:06d}.color.{'jpg' if Path(color_src).suffix.lower() in ('.jpg', '.jpeg') else 'png'}"


def source_name(path: Path, root: Path | None) -> str:
    """A source file as the capture names it: relative to its folder ``root`` where it lies inside it."""
    if root is not None:
        try:
            return str(Path(path).resolve().relative_to(Path(root).resolve()))
        except ValueError:
            pass
    return str(path)


def decodable(frames: list, skipped: list, where: Path, sizes: dict | None = None) -> list:
    """``frames`` whose colour image decodes (checked at 1/8 size, which is cheap); each other one is a frame
    the capture lost, like an absent one: appended to ``skipped`` with the reason, not fatal. None left is.
    ``sizes``: camera key -> (width, height) the model says each image has; an image of another size is refused
    in one line naming both (a model's images taken from the wrong folder are silently wrong otherwise)."""
    kept, seen = [], {}
    for fr in frames:
        key = Path(fr[0]).resolve()
        if key in seen:  # one image, listed twice: one pose is right at most
            first = seen[key]
            if not np.allclose(first[1], fr[1], atol=1e-9):
                moved = np.linalg.norm(first[1][:3, 3] - fr[1][:3, 3])
                raise DatasetError(f"{fr[0]}: listed twice in {where} with two poses ({moved:.4g} apart): an image "
                                   "has one pose; remove one of the entries")
            skipped.append(f"{fr[0]}: listed twice with the same pose (kept once)")
            continue
        seen[key] = fr
        img = cv2.imread(str(fr[0]), cv2.IMREAD_UNCHANGED if sizes else cv2.IMREAD_REDUCED_COLOR_8)
        if img is None:
            skipped.append(f"{fr[0]}: unreadable colour image")
            continue
        if fr[2] is not None and sizes and fr[2].shape[:2] != tuple(sizes[fr[-1]])[::-1]:
            w, h = sizes[fr[-1]]
            raise DatasetError(f"{fr[0]}: its depth map is {fr[2].shape[1]}x{fr[2].shape[0]}, its camera {w}x{h}: "
                               "depth must be registered to the colour image at its size")
        if sizes and (img.shape[1], img.shape[0]) != tuple(sizes[fr[-1]]):
            w, h = sizes[fr[-1]]
            if isinstance(fr[-1], int):  # a COLMAP camera id: the usual cause is the images' folder
                raise DatasetError(f"{fr[0]}: image is {img.shape[1]}x{img.shape[0]}, but its camera {fr[-1]} in {where} is "
                                   f"{w}x{h}: the model's images are elsewhere (--images DIR; an undistorted model's are "
                                   "PROJECT/dense/images)")
            raise DatasetError(f"{fr[0]}: image is {img.shape[1]}x{img.shape[0]}, but its camera in {where} is {w}x{h}: "
                               "a camera is calibrated at one size (resampling it would move every pixel's ray)")
        kept.append(fr)
    if frames and not kept:
        raise DatasetError(f"{where}: no colour image could be decoded; skipped: {skipped[-3:]}")
    return kept


def auto_test_every(n_frames: int) -> int:
    """Every how many frames a query where the user gave no --test-every: 10, or fewer for a small capture so
    that it still has queries (7 frames: every 2nd; 16: every 5th)."""
    return min(10, max(2, n_frames // 3))


def write_scene(out: Path, frames: list, cameras: dict, test_every: int | None, sparse_depth: bool = False,
                units: str = "m", depth_undistorted: bool = False, source_root: Path | None = None) -> dict:
    """``frames``: (colour path, pose, depth in mm or None, camera key), their colour images ``decodable``;
    ``cameras``: key -> (pinhole Intrinsics after undistortion, Undistorter or None). The most common camera is
    the scene's (``intrinsics.json``, with the camera before undistortion as ``"capture"``); a frame with another
    one gets its own ``frame-XXXXXX.intrinsics.json``. ``sources.json`` records which source file (relative to
    ``source_root``, the capture's folder) became which frame (``data.sevenscenes.read_sources``)."""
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
    scene_key = counts.most_common(1)[0][0]
    own_cameras, sources = 0, {}
    for name, items in seqs.items():
        d = out / name
        d.mkdir(parents=True, exist_ok=True)
        for i, (color, pose, depth, key) in enumerate(items):
            intr, undistort = cameras[key]
            own = intr if (intr, undistort) != cameras[scene_key] else None
            own_cameras += own is not None
            write_frame(d, i, color, pose, depth, undistort, own, depth_undistorted)
            sources[frame_name(name, i, color)] = source_name(Path(color), source_root)
    atomic.write_text(out / "TrainSplit.txt", "sequence1\n")
    atomic.write_text(out / "TestSplit.txt", "sequence2\n")
    write_intrinsics(out, scene_intr, sparse_depth, units, capture=cameras[scene_key][1])
    write_sources(out, sources, source_root)
    return {"units": units, "test_every": test_every, "test_every_chosen": chosen, "train": len(seqs["seq-01"]), "test": len(seqs["seq-02"]), "cameras": len(counts),
            "frames_with_own_camera": own_cameras}
