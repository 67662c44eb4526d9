"""NN-Net pair lists: the released text format, and generating new lists from poses and depth.

Format (one pair a line, 10 whitespace-separated columns, as released with NN-Net)::

    img1 img2 scene_id t_x t_y t_z q_w q_x q_y q_z

``img1`` is the database image and ``img2`` the query, as paths relative to the
scene folder (``/seq-03/frame-000204.color.png``); ``t = t2 - t1`` is the
world-frame difference of the camera centres (metres) and ``q = q1^-1 q2`` with
q_w >= 0. Scene ids 0-6 are chess, fire, heads, office, pumpkin, redkitchen,
stairs. For other scenes the ids index the list in ``<file>.scenes.json``, which
is written beside the file and read back automatically.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Sequence
from urllib.parse import quote, unquote

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.data.sevenscenes import SCENES, DatasetError, Scene
from distillpose_jax.geometry import relative_pose, rotation_error_deg

UNIT_TOLERANCE = 1e-3
KINDS = ("easy", "medium", "hard")
CAMNET_HEADER = "# camnet-quadruplets v1: scene anchor " + " ".join(f"{k} {k}_theta1 {k}_theta2 {k}_rotation_deg" for k in KINDS)

MIN_TRAIN_FRAMES = 20  # a capture with fewer training frames cannot give the pairs and quadruplets of one batch


@dataclasses.dataclass
class PairList:
    """Pairs as columns. ``scenes[i]`` is the scene name of pair i."""

    db: list[str]
    query: list[str]
    scenes: list[str]
    t: np.ndarray  # (N, 3)
    q: np.ndarray  # (N, 4)
    overlap: np.ndarray | None = None  # min of both frustum overlaps, when known (not in the file format)

    def __len__(self) -> int:
        return len(self.db)


def scene_mapping_path(path: str | os.PathLike) -> Path:
    return Path(str(path) + ".scenes.json")


def read_text(path: Path) -> str:
    """A list file as text: UTF-8 (a byte-order mark is dropped); anything else is an error naming the file."""
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text (byte {e.start}: {e.reason})") from None


def read_scene_mapping(path: Path) -> list[str]:
    """``{"scenes": [...]}`` beside a pair list; a malformed file is an error naming it."""
    try:
        names = json.loads(read_text(path))["scenes"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: expected JSON {{\"scenes\": [names]}} ({type(e).__name__}: {e})") from None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DatasetError(f"{path}: \"scenes\" must be a list of scene names")
    return names


def read_nnnet_pairs(path: str | os.PathLike, scene_names: Sequence[str] | None = None) -> PairList:
    """Read a pair list; every malformed line is an error naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: pair list not found")
    if scene_names is None:
        side = scene_mapping_path(path)
        scene_names = read_scene_mapping(side) if side.is_file() else SCENES
    db, query, scenes, ts, qs = [], [], [], [], []
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        cols = line.split()
        if not cols or cols[0].startswith("#"):
            continue
        where = f"{path}:{lineno}"
        if len(cols) != 10:
            raise DatasetError(f"{where}: expected 10 columns (img1 img2 scene_id t_x t_y t_z q_w q_x q_y q_z), got {len(cols)}")
        try:
            sid = int(cols[2])
            vals = np.array([float(v) for v in cols[3:]])
        except ValueError:
            raise DatasetError(f"{where}: scene id and pose columns must be numeric: {line.strip()!r}") from None
        if not np.all(np.isfinite(vals)):
            raise DatasetError(f"{where}: non-finite pose values")
        if not 0 <= sid < len(scene_names):
            raise DatasetError(f"{where}: scene id {sid} outside the mapping 0..{len(scene_names) - 1} ({', '.join(scene_names)})")
        norm = np.linalg.norm(vals[3:])
        if abs(norm - 1) > UNIT_TOLERANCE:
            raise DatasetError(f"{where}: quaternion norm is {norm:.6f}, not unit")
        db.append(cols[0])
        query.append(cols[1])
        scenes.append(scene_names[sid])
        ts.append(vals[:3])
        qs.append(vals[3:])
    return PairList(db, query, scenes, np.array(ts).reshape(-1, 3), np.array(qs).reshape(-1, 4))


def write_nnnet_pairs(path: str | os.PathLike, pairs: PairList, scene_names: Sequence[str] | None = None) -> None:
    """Write the released format exactly (6 decimals); a non-7-Scenes mapping goes to ``<file>.scenes.json``."""
    path = Path(path)
    if scene_names is None:
        used = list(dict.fromkeys(pairs.scenes))
        scene_names = SCENES if set(used) <= set(SCENES) else sorted(used)
    index = {n: i for i, n in enumerate(scene_names)}
    lines = []
    for a, b, s, t, q in zip(pairs.db, pairs.query, pairs.scenes, pairs.t, pairs.q):
        lines.append(" ".join([a, b, str(index[s])] + [f"{v:.6f}" for v in (*t, *q)]))
    # The side file first, the list last: a list on disk always has its scene mapping beside it.
    side = scene_mapping_path(path)
    if tuple(scene_names) != SCENES:
        atomic.write_json(side, {"scenes": list(scene_names)}, indent=1)
    atomic.write_text(path, "".join(line + "\n" for line in lines))
    if tuple(scene_names) == SCENES and side.exists():
        side.unlink()


LABEL_TOLERANCE_M, LABEL_TOLERANCE_DEG = 1e-3, 0.1  # the released lists print six decimals


def check_pairs_against(pairs: PairList, scenes: dict[str, Scene], path: str | os.PathLike = "pair list",
                        train_only: bool = False) -> None:
    """Every named frame exists (``train_only``: is a training frame) and every label matches the poses.

    A list whose translations are sign-flipped, or whose img1 / img2 are swapped, fails here on its first bad
    pair (file, pair number, frames, label against the poses) instead of training on wrong labels.
    """
    split = "training" if train_only else "dataset"
    by = {n: {f.name: f for f in (sc.train if train_only else sc.train + sc.test)} for n, sc in scenes.items()}
    frames_db, frames_q = [], []
    for i, (a, b, s) in enumerate(zip(pairs.db, pairs.query, pairs.scenes)):
        if s not in by:
            raise DatasetError(f"{path}: pair {i + 1} names scene {s!r}, not in the dataset ({', '.join(by)})")
        for img in (a, b):
            if img not in by[s]:
                raise DatasetError(f"{path}: pair {i + 1} names frame {s}{img}, which is not a {split} frame")
        frames_db.append(by[s][a])
        frames_q.append(by[s][b])
    if not frames_db:
        return
    t, q = pair_labels(frames_db, frames_q)
    dt = np.linalg.norm(t - pairs.t, axis=1)
    dr = np.asarray(rotation_error_deg(q, pairs.q))
    bad = np.nonzero((dt > LABEL_TOLERANCE_M) | (dr > LABEL_TOLERANCE_DEG))[0]
    if len(bad):
        i = int(bad[0])
        raise DatasetError(
            f"{path}: pair {i + 1} ({pairs.scenes[i]}{pairs.db[i]} -> {pairs.query[i]}) has label t = "
            f"{np.round(pairs.t[i], 4).tolist()}, the poses give {np.round(t[i], 4).tolist()} ({dt[i]:.3f} m, "
            f"{dr[i]:.2f} deg apart; {len(bad)} of {len(pairs)} pairs disagree): expected t = t_query - t_db and "
            "q = q_db^-1 q_query with img1 the database image")


def check_quadruplets_against(quads: "Quadruplets", scenes: dict[str, Scene], path: str | os.PathLike = "quadruplet list",
                               train_only: bool = False) -> None:
    """Every anchor and partner names a frame of the dataset (``train_only``: a training frame)."""
    split = "training" if train_only else "dataset"
    names = {n: {f.name for f in (sc.train if train_only else sc.train + sc.test)} for n, sc in scenes.items()}
    for i, s in enumerate(quads.scenes):
        if s not in names:
            raise DatasetError(f"{path}: quadruplet {i + 1} names scene {s!r}, not in the dataset ({', '.join(names)})")
        for kind, name in [("anchor", quads.anchor[i])] + [(k, quads.partner[k][i]) for k in KINDS]:
            if name not in names[s]:
                raise DatasetError(f"{path}: quadruplet {i + 1} names {kind} frame {s}{name}, which is not a {split} frame")


def pair_labels(db_frames, q_frames, frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
    """(t_rel, q_rel) of frame pairs, from the geometry module."""
    t_db = np.stack([f.t for f in db_frames])
    q_db = np.stack([f.q for f in db_frames])
    t_q = np.stack([f.t for f in q_frames])
    q_q = np.stack([f.q for f in q_frames])
    t, q = relative_pose(t_db, q_db, t_q, q_q, frame=frame)
    return np.asarray(t, np.float64), np.asarray(q, np.float64)


@dataclasses.dataclass
class Quadruplets:
    """CamNet quadruplets: per anchor one easy, one medium and one hard partner, with their statistics."""

    scenes: list[str]
    anchor: list[str]
    partner: dict[str, list[str]]  # kind -> names
    theta1: dict[str, np.ndarray]  # kind -> overlap anchor->partner
    theta2: dict[str, np.ndarray]  # kind -> overlap partner->anchor
    rotation_deg: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.anchor)


def _encode(name: str) -> str:
    """A name as one whitespace-free column: percent-encoding of whitespace and '%' (read back with unquote)."""
    return quote(name, safe="/-_.+~:@()[]!$&'*,;=")


def write_quadruplets(path: str | os.PathLike, quads: Quadruplets) -> None:
    """One anchor a line: ``scene anchor`` then, per kind, ``name theta1 theta2 rotation_deg`` (14 columns)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [CAMNET_HEADER]
    for i, (s, a) in enumerate(zip(quads.scenes, quads.anchor)):
        cols = [_encode(s), _encode(a)]  # a scene folder named 'my kitchen' must stay one column
        for k in KINDS:
            cols += [_encode(quads.partner[k][i]), f"{quads.theta1[k][i]:.6f}", f"{quads.theta2[k][i]:.6f}", f"{quads.rotation_deg[k][i]:.6f}"]
        lines.append(" ".join(cols))
    atomic.write_text(path, "".join(line + "\n" for line in lines))


def read_quadruplets(path: str | os.PathLike) -> Quadruplets:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: quadruplet list not found")
    q = Quadruplets([], [], {k: [] for k in KINDS}, {k: [] for k in KINDS}, {k: [] for k in KINDS}, {k: [] for k in KINDS})
    for lineno, line in enumerate(read_text(path).splitlines(), 1):
        cols = line.split()
        if not cols or cols[0].startswith("#"):
            continue
        if len(cols) != 14:
            raise DatasetError(f"{path}:{lineno}: expected 14 columns (scene anchor, then name theta1 theta2 rotation_deg "
                               f"for easy, medium, hard), got {len(cols)}")
        q.scenes.append(unquote(cols[0]))
        q.anchor.append(unquote(cols[1]))
        for j, k in enumerate(KINDS):
            name, *vals = cols[2 + 4 * j : 6 + 4 * j]
            try:
                t1, t2, r = (float(v) for v in vals)
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: overlap and rotation columns must be numeric") from None
            if not (0 <= t1 <= 1 and 0 <= t2 <= 1 and 0 <= r <= 180):
                raise DatasetError(f"{path}:{lineno}: {k} overlaps must be in [0, 1] and rotation in [0, 180]")
            q.partner[k].append(unquote(name))
            q.theta1[k].append(t1)
            q.theta2[k].append(t2)
            q.rotation_deg[k].append(r)
    for d in (q.theta1, q.theta2, q.rotation_deg):
        for k in KINDS:
            d[k] = np.asarray(d[k], np.float64)
    return q
