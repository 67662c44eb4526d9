"""TUM RGB-D sequences (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``) -> the 7-Scenes layout.

Colour, depth and ground truth are associated by timestamp as the benchmark's ``associate.py`` does (candidate
pairs within ``max_difference`` seconds, matched greedily by smallest difference, each entry used once). TUM's
ground truth is already camera-to-world with OpenCV camera axes; only the quaternion order changes (x y z w ->
w x y z). Depth PNGs are 5000 per metre; without ``depth.txt`` (or a ``depth/`` folder) the sequence is a
depth-free scene; without ``rgb.txt`` the ``rgb/`` folder's timestamped file names are the list.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import jax
import numpy as np

from distillpose_jax import geometry
from distillpose_jax.data.importers.scene import decodable, write_scene
from distillpose_jax.data.cameras import Intrinsics
from distillpose_jax.data.sevenscenes import MAX_TRANSLATION_M, DatasetError
from distillpose_jax.infra.errors import ConfigError, read_text_file

TUM_DEPTH_PER_METRE = 5000.0
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # the TUM benchmark's ROS default; fr1/2/3 differ slightly
# The command line's options of this format: (flag, argparse keywords); ``options`` turns them into keywords.
ARGUMENTS = [("--max-difference", {"type": float, "default": 0.02, "help": "timestamp tolerance in seconds"}),
             ("--intrinsics", {"help": "fx,fy,cx,cy (default: the benchmark's 525,525,319.5,239.5)"})]


def options(args) -> dict:
    """``import_tum``'s keywords from the parsed command line; a bad --intrinsics is one line."""
    kw = {"max_difference": args.max_difference, "intrinsics": TUM_DEFAULT_INTRINSICS}
    if args.intrinsics:
        try:
            vals = tuple(float(v) for v in args.intrinsics.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 4:
            raise ConfigError(f"--intrinsics expects fx,fy,cx,cy, got {args.intrinsics!r}")
        if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
            raise ConfigError(f"--intrinsics: fx and fy must be positive and every value finite, got {args.intrinsics!r}")
        kw["intrinsics"] = vals
    return kw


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
    for lineno, line in enumerate(read_text_file(path).splitlines(), 1):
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


def _first_size(frames: list, skipped: list, src: Path) -> tuple[int, int]:
    """(height, width) of the first decodable colour image: every frame of a sequence must have it."""
    for fr in frames:
        img = cv2.imread(str(fr[0]), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img.shape[:2]
    raise DatasetError(f"{src}: no colour image could be decoded; skipped: {skipped[-3:]}")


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
        if not color.is_file():  # absent frames are normal: skipped and listed
            skipped.append(f"{name}: named in rgb.txt but not found")
            continue
        if j is None:
            frames.append((color, pose, None, None))
            continue
        dpath = src / depth[j][1][0]
        if not dpath.is_file():
            skipped.append(f"{name}: its depth {depth[j][1][0]} is named in depth.txt but not found")
            continue
        frames.append((color, pose, _depth_mm(dpath), None))
    if not frames:
        raise DatasetError(f"{src}: no frame has colour, depth and a ground-truth pose; skipped: {skipped[:3]}")
    h, w = _first_size(frames, skipped, src)
    frames = decodable(frames, skipped, src, {None: (w, h)})
    camera = _camera(intrinsics, w, h, src)
    counts = write_scene(out, frames, {None: (camera, None)}, test_every, source_root=src)
    convention = ("TUM ground truth is camera-to-world in OpenCV axes already; quaternion reordered "
                  "(qx qy qz qw -> w x y z), " + ("depth rescaled from 5000/m to millimetres" if has_depth else
                                                  "no depth.txt: a depth-free scene (pairs and quadruplets from poses "
                                                  "with an assumed depth)"))
    return {"format": "tum", "frames": len(frames), **counts, "skipped": skipped, "convention": convention}


def _depth_mm(dpath: Path) -> np.ndarray:
    """A TUM depth PNG (5000 per metre) as the layout's uint16 millimetres."""
    raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise DatasetError(f"{dpath}: depth must be a 16-bit PNG (TUM: 5000 per metre)")
    return np.round(raw.astype(np.float64) * (1000.0 / TUM_DEPTH_PER_METRE)).astype(np.uint16)


def _camera(intrinsics, w: int, h: int, src: Path) -> Intrinsics:
    """The sequence's camera at its images' size: the benchmark's (given at 640x480) scaled, or ``--intrinsics``."""
    fx, fy, cx, cy = intrinsics
    if tuple(intrinsics) == TUM_DEFAULT_INTRINSICS:
        return Intrinsics(fx, fy, cx, cy, 640, 480).scaled(w, h)
    if not (0 <= cx <= w and 0 <= cy <= h):
        raise DatasetError(f"--intrinsics: the principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} images of {src}")
    return Intrinsics(fx, fy, cx, cy, w, h)
