"""Procedural indoor scenes written in exactly the 7-Scenes layout.

Each scene is a room (a box a few metres across) with textured walls, floor and
ceiling and several textured box objects (furniture on the floor, pictures and
shelves on the walls). Rendering is a vectorised ray cast in numpy: every pixel
ray is intersected with the room's inner faces and with all objects at once
(slab method), the nearest hit is textured by a per-face procedural image and
shaded by a ceiling light (Lambert + ambient + falloff).

Cameras follow handheld-style trajectories: a smooth random path through the
free middle of the room with a steadily turning heading, small pitch and roll,
recorded at 30 Hz with 7-Scenes-like speed (roughly 0.1-0.3 m/s and 5-15 deg/s) and
written every ``frame_stride``-th frame. All sequences of a scene cover the
same space; the first ``n_train`` are listed in TrainSplit.txt, the rest in
TestSplit.txt.

Depth is the z-depth in millimetres (uint16) with Kinect-like holes written as
65535: beyond the range limit, at depth discontinuities, at grazing angles and
in random blobs. Everything is deterministic in the seed.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from distillpose_jax.infra import atomic
from distillpose_jax.infra.errors import ConfigError, check_range
from distillpose_jax.data.cameras import SEVEN_SCENES_INTRINSICS, Intrinsics, write_intrinsics

# Face ids: room faces 0..5 = (-x, +x, -y, +y, floor, ceiling); object faces follow.
_AXIS_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], np.float64)
TEXTURE_SIZE = 256
TEXEL_METRES = 0.02  # one texel covers 2 cm: textures repeat every ~5 m


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What ``bin/make-synthetic`` writes. The defaults are the quick-start set."""

    num_scenes: int = 4
    # 20 training sequences of 100 frames per scene: 7-Scenes has 1,000-7,000 training frames per scene,
    # and with 300 the relative-pose heads overfitted (docs/results.md).
    sequences_per_scene: int = 21
    n_train: int = 20  # first n_train sequences are training, the rest test
    frames_per_sequence: int = 100
    frame_stride: int = 10  # write every 10th frame of the 30 Hz trajectory
    width: int = 160  # the quick schedule feeds the network 32x32; 640x480 is what 7-Scenes has
    height: int = 120
    seed: int = 0
    max_depth_m: float = 4.5
    hole_fraction: float = 0.02

    def check(self) -> None:
        check_range("data.synthetic", self, ints={"num_scenes": (1, None), "sequences_per_scene": (2, None), "n_train": (1, None),
                                                  "frames_per_sequence": (1, None), "frame_stride": (1, None),
                                                  "width": (16, None), "height": (16, None)},
                    floats={"max_depth_m": (0.1, 65.0), "hole_fraction": (0, 1)})
        if self.n_train >= self.sequences_per_scene:
            raise ConfigError(f"data.synthetic.n_train ({self.n_train}) must be fewer than data.synthetic.sequences_per_scene "
                              f"({self.sequences_per_scene}): the rest are the test sequences")

    @property
    def intrinsics(self) -> Intrinsics:
        # 7-Scenes depth intrinsics scaled to the configured image size.
        return SEVEN_SCENES_INTRINSICS.scaled(self.width, self.height)


@dataclasses.dataclass
class RoomLayout:
    """Axis-aligned room [0, size] with axis-aligned box objects (world z is up)."""

    size: np.ndarray  # (3,)
    box_min: np.ndarray  # (M, 3)
    box_max: np.ndarray  # (M, 3)
    textures: np.ndarray  # (6 + 6M, T, T, 3) uint8, one per face
    light: np.ndarray  # (3,)
    free_min: np.ndarray  # camera region
    free_max: np.ndarray

    def to_json(self) -> dict:
        return {
            "size": self.size.tolist(),
            "boxes": [[a.tolist(), b.tolist()] for a, b in zip(self.box_min, self.box_max)],
            "light": self.light.tolist(),
        }

    def raycast(self, origins: np.ndarray, dirs: np.ndarray):
        """Nearest hit along ``origins + s dirs``. Returns (s, face id, hit point)."""
        o = np.broadcast_to(np.asarray(origins, np.float64), dirs.shape)
        # Zero direction components would give 0 * inf = nan in the slab test.
        d = np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
        inv = 1.0 / d
        # Room: exit through the inner faces.
        s_axes = (np.where(d > 0, self.size, 0.0) - o) * inv
        axis = np.argmin(s_axes, axis=-1)
        s = np.take_along_axis(s_axes, axis[:, None], -1)[:, 0]
        face = 2 * axis + (np.take_along_axis(d, axis[:, None], -1)[:, 0] > 0)
        if len(self.box_min) == 0:
            return s, face, o + s[:, None] * dirs
        # Objects, one axis at a time on (M, P) arrays (reductions over a length-3 axis are slow).
        enter = np.full((len(self.box_min), len(d)), -np.inf)
        leave = np.full_like(enter, np.inf)
        enter_axis = np.zeros(enter.shape, np.int64)
        for k in range(3):
            t0 = (self.box_min[:, k, None] - o[None, :, k]) * inv[None, :, k]
            t1 = (self.box_max[:, k, None] - o[None, :, k]) * inv[None, :, k]
            near = np.minimum(t0, t1)
            enter_axis = np.where(near > enter, k, enter_axis)
            enter = np.maximum(enter, near)
            leave = np.minimum(leave, np.maximum(t0, t1))
        enter = np.where((enter <= leave) & (enter > 1e-6), enter, np.inf)
        m = np.argmin(enter, axis=0)
        cols = np.arange(len(d))
        s_obj = enter[m, cols]
        obj_axis = enter_axis[m, cols]
        use_obj = s_obj < s
        # Entering through the face whose outward normal opposes the ray.
        obj_positive = np.take_along_axis(d, obj_axis[:, None], -1)[:, 0] < 0
        obj_face = 6 + 6 * m + 2 * obj_axis + obj_positive
        s = np.where(use_obj, s_obj, s)
        face = np.where(use_obj, obj_face, face)
        return s, face, o + s[:, None] * dirs

    def face_normals(self, face: np.ndarray) -> np.ndarray:
        local = face % 6
        normals = _AXIS_NORMALS[local]
        # Room faces are seen from inside: their normal points into the room.
        return np.where((face < 6)[:, None], -normals, normals)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from points to the nearest scene surface (0 on a surface)."""
        d_room = np.minimum(points, self.size - points).min(-1)
        q = np.maximum(self.box_min[None] - points[:, None], points[:, None] - self.box_max[None])
        outside = np.linalg.norm(np.maximum(q, 0), axis=-1)
        inside = np.minimum(q.max(-1), 0)
        d_boxes = np.abs(outside + inside).min(-1)
        return np.minimum(np.abs(d_room), d_boxes)


def _make_texture(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """A random texture: coloured noise at several scales plus shapes (posters, tiles, stripes)."""
    base = rng.uniform(40, 220, 3)
    img = np.empty((size, size, 3), np.float32)
    img[:] = base
    for cells, amp in ((4, 60), (16, 35), (64, 15)):
        noise = rng.normal(0, amp, (cells, cells, 3)).astype(np.float32)
        img += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    kind = rng.integers(0, 3)
    if kind == 0:  # stripes
        period = rng.integers(8, 40)
        stripe = (np.arange(size) // period) % 2
        img += (stripe[:, None, None] if rng.random() < 0.5 else stripe[None, :, None]) * rng.uniform(-70, 70, 3)
    elif kind == 1:  # tiles
        period = rng.integers(16, 64)
        yy, xx = np.mgrid[:size, :size]
        img += (((yy // period) + (xx // period)) % 2)[..., None] * rng.uniform(-60, 60, 3)
    for _ in range(rng.integers(4, 12)):  # posters, books, patches
        x0, y0 = rng.integers(0, size, 2)
        w, h = rng.integers(10, size // 3, 2)
        colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
        if rng.random() < 0.7:
            cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), colour, -1)
        else:
            cv2.circle(img, (int(x0), int(y0)), int(w // 2), colour, -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def make_layout(rng: np.random.Generator) -> RoomLayout:
    size = np.array([rng.uniform(4.0, 5.5), rng.uniform(3.5, 5.0), rng.uniform(2.5, 2.9)])
    mins, maxs = [], []
    for _ in range(int(rng.integers(4, 8))):  # furniture against the walls
        ext = np.array([rng.uniform(0.3, 1.4), rng.uniform(0.3, 0.8), rng.uniform(0.4, 1.6)])
        if rng.random() < 0.5:
            ext = ext[[1, 0, 2]]
        wall = rng.integers(0, 4)
        lo = np.zeros(3)
        ax, side = wall // 2, wall % 2
        other = 1 - ax
        lo[ax] = size[ax] - ext[ax] - 0.02 if side else 0.02
        lo[other] = rng.uniform(0.05, size[other] - ext[other] - 0.05)
        mins.append(lo)
        maxs.append(lo + ext)
    for _ in range(int(rng.integers(3, 6))):  # pictures and shelves on the walls
        wall = rng.integers(0, 4)
        ax, side = wall // 2, wall % 2
        other = 1 - ax
        ext = np.zeros(3)
        ext[ax] = rng.uniform(0.03, 0.3)
        ext[other] = rng.uniform(0.4, 1.2)
        ext[2] = rng.uniform(0.3, 0.9)
        lo = np.zeros(3)
        lo[ax] = size[ax] - ext[ax] if side else 0.0
        lo[other] = rng.uniform(0.05, size[other] - ext[other] - 0.05)
        lo[2] = rng.uniform(1.0, size[2] - ext[2] - 0.1)
        mins.append(lo)
        maxs.append(lo + ext)
    box_min, box_max = np.array(mins), np.array(maxs)
    textures = np.stack([_make_texture(rng) for _ in range(6 + 6 * len(mins))])
    margin = 1.0
    free_min = np.array([margin, margin, 1.1])
    free_max = np.array([size[0] - margin, size[1] - margin, 1.7])
    light = np.array([size[0] / 2, size[1] / 2, size[2] - 0.05])
    return RoomLayout(size, box_min, box_max, textures, light, free_min, free_max)


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, freqs: tuple[float, ...]) -> np.ndarray:
    """Sum of random sinusoids over n steps, each dimension in about [-1, 1]."""
    s = np.arange(n)[:, None]
    out = np.zeros((n, dims))
    for f in freqs:
        out += np.sin(2 * np.pi * f * s + rng.uniform(0, 2 * np.pi, dims)) * rng.uniform(0.5, 1.0, dims)
    return out / len(freqs)


def make_trajectory(rng: np.random.Generator, layout: RoomLayout, num_frames: int, frame_stride: int) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) of a handheld-style trajectory at 30 Hz, subsampled."""
    n = num_frames * frame_stride
    centre = (layout.free_min + layout.free_max) / 2
    half = (layout.free_max - layout.free_min) / 2
    # Periods of 7 to 20 s give handheld speeds of roughly 0.1-0.3 m/s in the free region.
    pos = centre + half * _smooth_noise(rng, n, 3, (1 / 600, 1 / 350, 1 / 200))
    yaw_rate = np.radians(rng.uniform(6, 12)) / 30 * rng.choice([-1, 1])
    yaw = rng.uniform(0, 2 * np.pi) + yaw_rate * np.arange(n) + 0.3 * _smooth_noise(rng, n, 1, (1 / 500, 1 / 260))[:, 0]
    roll = np.radians(6) * _smooth_noise(rng, n, 1, (1 / 450, 1 / 190))[:, 0]
    # Gaze: the camera looks at a point that circles the room near its walls and furniture, so
    # one surface is seen from many positions and angles (as when someone inspects a scene);
    # this is what yields CamNet 'medium' pairs (overlapping views, more than 60 degrees apart).
    room_c = layout.size / 2
    reach = 0.8 * (layout.size[:2] / 2)
    height = 0.5 + (layout.size[2] - 1.0) * (0.5 + 0.5 * _smooth_noise(rng, n, 1, (1 / 700, 1 / 330))[:, 0])
    target = np.stack([room_c[0] + reach[0] * np.cos(yaw), room_c[1] + reach[1] * np.sin(yaw), height], -1)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, -s * right + c * down
    poses = np.zeros((n, 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, down, fwd  # OpenCV camera: x right, y down, z forward
    poses[:, :3, 3] = pos
    poses[:, 3, 3] = 1.0
    return poses[::frame_stride][:num_frames]


def _face_uv(points: np.ndarray, face: np.ndarray) -> np.ndarray:
    """2D texture coordinates (metres) of hit points on their faces."""
    axis = (face % 6) // 2
    u_axis = np.where(axis == 0, 1, 0)
    v_axis = np.where(axis == 2, 1, 2)
    u = np.take_along_axis(points, u_axis[:, None], -1)[:, 0]
    v = np.take_along_axis(points, v_axis[:, None], -1)[:, 0]
    return np.stack([u, v], -1)


def render(layout: RoomLayout, pose: np.ndarray, intr: Intrinsics, rng: np.random.Generator | None = None,
           max_depth_m: float = 4.5, hole_fraction: float = 0.02):
    """Render (RGB uint8 (H, W, 3), depth uint16 mm (H, W), noise-free z-depth float (H, W))."""
    w, h = intr.width, intr.height
    vs, us = np.mgrid[:h, :w].astype(np.float64)
    rays_cam = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us)], -1).reshape(-1, 3)
    dirs = rays_cam @ pose[:3, :3].T  # camera z = 1, so the ray parameter is the z-depth
    s, face, points = layout.raycast(pose[:3, 3], dirs)
    normals = layout.face_normals(face)
    uv = _face_uv(points, face) / TEXEL_METRES
    tex = np.mod(np.floor(uv).astype(np.int64), TEXTURE_SIZE)
    colour = layout.textures[face, tex[:, 1], tex[:, 0]].astype(np.float32)
    to_light = layout.light - points
    dist = np.linalg.norm(to_light, axis=-1)
    lambert = np.clip(np.sum(normals * to_light, -1) / np.maximum(dist, 1e-6), 0, 1)
    shade = 0.35 + 0.9 * lambert / (1 + 0.08 * dist**2)
    rgb = np.clip(colour * shade[:, None], 0, 255).reshape(h, w, 3)
    depth = s.reshape(h, w)
    if rng is None:
        rng = np.random.default_rng(0)
    rgb = rgb.astype(np.uint8)
    # Kinect-like depth: quadratic noise, and holes at range, edges, grazing angles and blobs.
    noisy = depth + rng.normal(0, 1.5e-3, depth.shape) * depth**2
    cos_incidence = np.abs(np.sum(normals * dirs, -1) / np.linalg.norm(dirs, axis=-1)).reshape(h, w)
    grad = np.maximum(np.abs(np.diff(depth, axis=0, append=depth[-1:])), np.abs(np.diff(depth, axis=1, append=depth[:, -1:])))
    edges = cv2.dilate((grad > 0.08 * depth).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    blob_noise = cv2.resize(rng.random((max(h // 16, 1), max(w // 16, 1))).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    blobs = blob_noise < np.quantile(blob_noise, hole_fraction)
    invalid = (depth > max_depth_m) | edges | (cos_incidence < 0.1) | blobs | ~np.isfinite(depth)
    depth_mm = np.clip(np.round(noisy * 1000), 1, 65534).astype(np.uint16)
    depth_mm[invalid] = 65535
    return rgb, depth_mm, depth


def _write_pose(path: Path, pose: np.ndarray) -> None:
    atomic.savetxt(path, pose, fmt="%.18e")


def _scene_layout(cfg: SyntheticConfig, k: int) -> RoomLayout:
    return make_layout(np.random.default_rng([cfg.seed, k]))


def _write_sequence(args) -> int:
    """Render and write one sequence (a worker task; deterministic in (seed, scene, sequence))."""
    cfg, out, k, seq = args
    layout = _scene_layout(cfg, k)
    rng = np.random.default_rng([cfg.seed, k, seq])
    seq_dir = Path(out) / scene_names(cfg)[k] / f"seq-{seq:02d}"
    seq_dir.mkdir(parents=True, exist_ok=True)
    poses = make_trajectory(rng, layout, cfg.frames_per_sequence, cfg.frame_stride)
    for i, pose in enumerate(poses):
        rgb, depth_mm, _ = render(layout, pose, cfg.intrinsics, rng, cfg.max_depth_m, cfg.hole_fraction)
        stem = seq_dir / f"frame-{i:06d}"
        atomic.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        atomic.imwrite(f"{stem}.depth.png", depth_mm)
        _write_pose(Path(f"{stem}.pose.txt"), pose)
    return len(poses)


def _write_scene_files(cfg: SyntheticConfig, out: Path, k: int) -> None:
    scene_dir = out / scene_names(cfg)[k]
    scene_dir.mkdir(parents=True, exist_ok=True)
    write_intrinsics(scene_dir, cfg.intrinsics)
    seq_ids = list(range(1, cfg.sequences_per_scene + 1))
    atomic.write_text(scene_dir / "TrainSplit.txt", "".join(f"sequence{i}\n" for i in seq_ids[: cfg.n_train]))
    atomic.write_text(scene_dir / "TestSplit.txt", "".join(f"sequence{i}\n" for i in seq_ids[cfg.n_train:]))
    layout = _scene_layout(cfg, k)
    atomic.write_json(scene_dir / "scene.json", {"seed": [cfg.seed, k], **layout.to_json()}, indent=1)


def scene_names(cfg: SyntheticConfig) -> list[str]:
    return [f"synth{i:02d}" for i in range(cfg.num_scenes)]


def generate_dataset(out: str | Path, cfg: SyntheticConfig = SyntheticConfig(), verbose: bool = True,
                     workers: int | None = None) -> Path:
    """Write ``cfg.num_scenes`` scenes under ``out`` in the 7-Scenes layout; returns ``out``.

    Sequences are rendered in parallel worker processes (default: one per core);
    the output does not depend on the number of workers.
    """
    if not 1 <= cfg.n_train < cfg.sequences_per_scene:
        raise ValueError(f"need 1 <= n_train < sequences_per_scene, got {cfg.n_train} and {cfg.sequences_per_scene}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    total = cfg.num_scenes * cfg.sequences_per_scene * cfg.frames_per_sequence
    start = time.perf_counter()
    for k in range(cfg.num_scenes):
        _write_scene_files(cfg, out, k)
    tasks = [(cfg, str(out), k, seq) for k in range(cfg.num_scenes) for seq in range(1, cfg.sequences_per_scene + 1)]
    workers = workers or min(len(tasks), os.cpu_count() or 1)
    with tqdm(total=total, desc="rendering synthetic scenes", unit="frame", disable=not verbose) as bar:
        if workers <= 1:
            for t in tasks:
                bar.update(_write_sequence(t))
        else:
            # spawn, not fork: the caller may already run JAX's thread pools.
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for n in pool.imap_unordered(_write_sequence, tasks):
                    bar.update(n)
    atomic.write_json(out / "synthetic.json", dataclasses.asdict(cfg), indent=1)
    if verbose:
        print(f"wrote {total} frames of {cfg.num_scenes} scenes in {time.perf_counter() - start:.1f} s")
    return out
