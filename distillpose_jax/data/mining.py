"""Generate training pairs from poses and depth: NN-Net pairs here, CamNet quadruplets in ``data.camnet``.

Both work per scene on its training frames. Every frame's depth is loaded once,
subsampled on the mining stride and kept in memory; bilateral frustum overlaps
theta(a->c), theta(c->a) between a chunk of anchors and their candidates are one
jitted, vmapped call (fixed shapes, so it compiles once per scene size).

A frame without depth gets ``assumed_depth_m`` at every pixel (a fronto-parallel plane), which turns
its frustum overlaps into pure view-cone overlaps: NN-Net pairs and CamNet quadruplets of a depth-free
scene come from its poses alone (README, "Your own scene", says how that differs from real depth).
"""

from __future__ import annotations

import dataclasses
import functools
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from distillpose_jax import geometry
from distillpose_jax.data.images import pad_rows
from distillpose_jax.data.pairs import MIN_TRAIN_FRAMES, PairList, pair_labels
from distillpose_jax.data.viewing import subject_distance
from distillpose_jax.infra.errors import ConfigError, check_range, note
from distillpose_jax.data.sevenscenes import DatasetError, Scene, load_depth


@dataclasses.dataclass(frozen=True)
class NNNetPairConfig:
    pairs_per_frame: int = 4
    candidates: int = 200  # random partners examined per frame
    min_overlap: float = 0.2  # both directions at least this ("sufficiently overlapping fields of view")
    max_overlap: float = 0.85  # and not both above this: near-duplicates collapse the model to 'no motion'
    min_translation_m: float = 0.1  # a pair closer than this ...
    min_rotation_deg: float = 5.0  # ... and with less rotation than this is a near-duplicate
    # Extra partners per frame drawn only among the valid ones within ``near_max_translation_m``: retrieval
    # returns neighbours closer than the typical overlapping pair, and a head that rarely trains on them
    # adds a near-constant offset to a close neighbour (docs/history.md, "Where the head loses, close pairs").
    near_pairs_per_frame: int = 0
    near_max_translation_m: float = 0.35
    stride: int = 8
    seed: int = 0
    # Only for frames without depth: the depth their overlaps assume. 0: derived per scene (``assumed_depth``: the
    # median depth of its frames with depth, else where the cameras' optical axes meet, ``data.viewing``).
    assumed_depth_m: float = 0.0
    # Small or unusual captures: where fewer than ``min_frame_fraction`` of the frames have a valid partner, the
    # overlap thresholds move (max_overlap up to 0.98, min_overlap down to 0.05) until that many do, each change
    # printed; nnnet.adapt=false keeps the configured values.
    adapt: bool = True
    min_frame_fraction: float = 0.5

    def check(self) -> None:
        check_range("nnnet", self, ints={"pairs_per_frame": (1, None), "candidates": (1, None), "near_pairs_per_frame": (0, None),
                                         "stride": (1, None)},
                    floats={"min_overlap": (0, 1), "max_overlap": (0, 1), "min_translation_m": (0, None),
                            "min_rotation_deg": (0, 180), "near_max_translation_m": (0, None), "assumed_depth_m": (0, None),
                            "min_frame_fraction": (0, 1)})
        if self.min_overlap > self.max_overlap:
            raise ConfigError(f"nnnet.min_overlap ({self.min_overlap}) must not exceed nnnet.max_overlap ({self.max_overlap})")


FALLBACK_DEPTH_M = 2.0  # where nothing else says: every camera looks the same way and no frame has depth


def assumed_depth(scene: Scene, setting: float) -> tuple[float, str]:
    """(depth, where it came from) that frames without depth assume: ``setting`` where it is set (> 0), else the
    median depth of the scene's training frames that have depth, else where their optical axes meet (the
    camera-to-subject distance, ``data.viewing.subject_distance``), else ``FALLBACK_DEPTH_M``. In the poses' units."""
    if setting > 0:
        return float(setting), "the setting"
    with_depth = [f for f in scene.train if f.depth_path is not None]
    if with_depth and not scene.sparse_depth:
        meds = [float(np.median(d[d > 0])) for d in (load_depth(f.depth_path) for f in with_depth[:: max(1, len(with_depth) // 20)])
                if np.any(d > 0)]
        if meds:
            return float(np.median(meds)), "the median depth of the frames with depth"
    dist = subject_distance(np.stack([f.pose for f in scene.train])) if len(scene.train) >= 2 else None
    if dist is not None and np.isfinite(dist) and dist > 0:
        return dist, "where the cameras' optical axes meet"
    return FALLBACK_DEPTH_M, "a fallback: the poses do not say (every camera looks the same way)"


def scene_depths(scene: Scene, stride: int, assumed_depth_m: float | None = None, progress: bool = True,
                 frames=None) -> np.ndarray:
    """Subsampled depth (N, h, w) of the scene's training frames (or ``frames``), metres, 0 = invalid.

    A frame with its own camera (``Frame.intrinsics``) is brought onto the scene camera's pixel grid first
    (``reference_grid_depth``), so every frame shares one sampling grid; its own K, scaled to that grid, is
    ``frame_K``'s."""
    intr = scene.intrinsics
    shape = (len(range(0, intr.height, stride)), len(range(0, intr.width, stride)))
    frames = scene.train if frames is None else frames
    if assumed_depth_m is None and any(f.depth_path is None for f in frames):
        missing = next(f for f in frames if f.depth_path is None)
        raise DatasetError(
            f"{scene.root}: frame {missing.name} has no depth.png and no depth to assume was given "
            "(assumed_depth_m)"
        )
    out = np.empty((len(frames),) + shape, np.float32)
    if assumed_depth_m is not None and any(f.depth_path is None for f in frames):
        assumed_depth_m = assumed_depth(scene, assumed_depth_m)[0]
    loading = [f for f in frames if f.depth_path is not None]  # a bar only where there is depth to load
    bar = tqdm(total=len(loading), desc=f"{scene.name}: loading depth", unit="frame",
               disable=not progress or not loading, file=sys.stderr)
    for i, f in enumerate(frames):
        if f.depth_path is None:  # only this frame's overlaps assume a depth; the others keep their own
            out[i] = assumed_depth_m
            continue
        bar.update()
        d = load_depth(f.depth_path)
        own = scene.frame_intrinsics(f)
        if d.shape != (own.height, own.width):
            raise DatasetError(f"{f.depth_path}: depth is {d.shape[1]}x{d.shape[0]}, intrinsics say {own.width}x{own.height}")
        d = reference_grid_depth(d, intr.width, intr.height, scene.sparse_depth)
        out[i] = pool_sparse_depth(d, stride) if scene.sparse_depth else d[::stride, ::stride]
    bar.close()
    return out


def reference_grid_depth(depth: np.ndarray, width: int, height: int, sparse: bool = False) -> np.ndarray:
    """Depth of a frame (its own camera's size) on a ``width`` x ``height`` grid: pixel (u, v) goes to the pixel
    nearest (u width / w, v height / h), the map ``Intrinsics.scaled`` applies to K. Dense depth by nearest neighbour;
    sparse depth point by point (the nearest point where several land in one pixel), so none is lost."""
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth
    if not sparse:
        return cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
    vs, us = np.nonzero(np.isfinite(depth) & (depth > 0))
    out = np.full((height, width), np.inf, np.float32)
    tv = np.clip(np.floor(vs * height / h + 0.5).astype(np.int64), 0, height - 1)  # u -> u width / w, as K scales
    tu = np.clip(np.floor(us * width / w + 0.5).astype(np.int64), 0, width - 1)
    np.minimum.at(out, (tv, tu), depth[vs, us].astype(np.float32))
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32)


def frame_K(scene: Scene, frames) -> np.ndarray:
    """(N, 3, 3) float32: each frame's camera on the scene camera's grid (``reference_grid_depth``)."""
    ref = scene.intrinsics
    return np.stack([scene.frame_intrinsics(f).scaled(ref.width, ref.height).K for f in frames]).astype(np.float32)


def training_depths(scene: Scene, stride: int, assumed_depth_m: float, progress: bool = True) -> np.ndarray:
    """``scene_depths`` of the training frames, saying when some or all of them assume ``assumed_depth_m``
    (``say_assumed_depth``)."""
    say_assumed_depth(scene, assumed_depth_m)
    return scene_depths(scene, stride, assumed_depth_m, progress)


def say_assumed_depth(scene: Scene, assumed_depth_m: float) -> None:
    """A note for a depth-free scene (the depth assumed, and where it came from); a warning, shown under --quiet
    too, naming the first frames when only some lack depth."""
    missing = [f for f in scene.train if f.depth_path is None]
    if not missing:
        return
    depth, source = assumed_depth(scene, assumed_depth_m)
    units = "m" if scene.units == "m" else "units"
    if len(missing) == len(scene.train):
        note(f"note: {scene.name}: no depth, pose-based overlaps with an assumed depth of {depth:.3g} {units} "
             f"({source}; --set nnnet.assumed_depth_m / camnet.assumed_depth_m overrides)")
    else:  # the pairs of these frames rest on an assumption
        names = ", ".join(f.name for f in missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
        print(f"warning: {scene.name}: {len(missing)} of {len(scene.train)} training frames have no depth.png ({names}); "
              f"their overlaps assume a depth of {depth:.3g} {units} ({source}), the other frames use their own depth",
              file=sys.stderr)


def pool_sparse_depth(depth: np.ndarray, stride: int) -> np.ndarray:
    """Subsample a sparse depth map (values at a few pixels, 0 elsewhere) by cells of ``stride``: each cell
    keeps its nearest valid value, so an observed point is never lost between the sampled pixels. The
    overlap then projects it from the cell's sampled pixel, at most ``stride`` pixels from where it was seen."""
    h, w = depth.shape
    hh, ww = len(range(0, h, stride)), len(range(0, w, stride))
    padded = np.zeros((hh * stride, ww * stride), np.float32)
    padded[:h, :w] = np.where(np.isfinite(depth) & (depth > 0), depth, 0)
    cells = padded.reshape(hh, stride, ww, stride).transpose(0, 2, 1, 3).reshape(hh, ww, -1)
    near = np.where(cells > 0, cells, np.inf).min(-1)
    return np.where(np.isfinite(near), near, 0).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("image_size", "stride"))
def bilateral_overlaps(depth_a, pose_a, depth_c, pose_c, K, image_size, stride, K_a=None, K_c=None):
    """theta(a->c), theta(c->a) for anchors (A, h, w)/(A, 4, 4) and candidates (A, C, h, w)/(A, C, 4, 4).

    One camera ``K`` for all, or one per frame: ``K_a`` (A, 3, 3) and ``K_c`` (A, C, 3, 3)."""
    a_shape, c_shape = depth_a.shape[:1] + (3, 3), depth_c.shape[:2] + (3, 3)
    K_a = jnp.broadcast_to(K, a_shape) if K_a is None else K_a
    K_c = jnp.broadcast_to(K, c_shape) if K_c is None else K_c

    def one(d_a, p_a, k_a, d_c, p_c, k_c):
        fwd = geometry.overlap_from_sampled_depth(d_a, p_a, p_c, k_a, image_size, stride, k_c)
        bwd = geometry.overlap_from_sampled_depth(d_c, p_c, p_a, k_c, image_size, stride, k_a)
        return fwd, bwd

    per_candidate = jax.vmap(one, in_axes=(None, None, None, 0, 0, 0))
    return jax.vmap(per_candidate)(depth_a, pose_a, K_a, depth_c, pose_c, K_c)


def candidate_stats(scene: Scene, depths: np.ndarray, rng: np.random.Generator, n_candidates: int, stride: int,
                     progress: bool, anchors=None, anchor_depths=None, chunk: int = 16):
    """For every anchor, random training-frame candidates and their (theta1, theta2, rotation, translation).

    Anchors default to the training frames themselves (a frame is never its own
    candidate); validation uses test frames as anchors against training candidates.
    """
    train = scene.train
    self_pairs = anchors is None
    if self_pairs:
        anchors, anchor_depths = train, depths
    n_train, n = len(train), len(anchors)
    if n_train < 2:
        raise DatasetError(f"{scene.root}: needs at least 2 training frames to make pairs, has {n_train}")
    c = min(n_candidates, n_train - 1 if self_pairs else n_train)
    cand = np.empty((n, c), np.int64)
    for i in range(n):
        if self_pairs:
            others = rng.choice(n_train - 1, c, replace=False)
            cand[i] = others + (others >= i)  # skip i itself
        else:
            cand[i] = rng.choice(n_train, c, replace=False)
    poses = np.stack([f.pose for f in train]).astype(np.float32)
    quats = np.stack([f.q for f in train])
    a_poses = np.stack([f.pose for f in anchors]).astype(np.float32)
    a_quats = np.stack([f.q for f in anchors])
    K = jnp.asarray(scene.intrinsics.K, jnp.float32)
    size = scene.intrinsics.image_size
    per_frame = any(f.intrinsics is not None for f in list(train) + list(anchors))
    Ks, a_Ks = (frame_K(scene, train), frame_K(scene, anchors)) if per_frame else (None, None)
    th1 = np.empty((n, c), np.float32)
    th2 = np.empty((n, c), np.float32)
    # counted in frames, and no bar for one chunk: a bar of one item says nothing
    bar = tqdm(total=n, desc=f"{scene.name}: frustum overlaps", unit="frame", disable=not progress or n <= chunk,
               file=sys.stderr)
    for start in range(0, n, chunk):
        idx = np.arange(start, min(start + chunk, n))
        pad = pad_rows(idx, chunk)  # fixed shape: one compilation
        own_K = (a_Ks[pad], Ks[cand[pad]]) if per_frame else (None, None)  # None: the scene's K for every frame
        a, b = bilateral_overlaps(anchor_depths[pad], a_poses[pad], depths[cand[pad]], poses[cand[pad]], K, size, stride,
                                  *own_K)
        th1[idx], th2[idx] = np.asarray(a)[: len(idx)], np.asarray(b)[: len(idx)]
        bar.update(len(idx))
    bar.close()
    rot = np.asarray(geometry.rotation_error_deg(a_quats[:, None], quats[cand]))
    trans = np.linalg.norm(a_poses[:, None, :3, 3] - poses[cand][..., :3, 3], axis=-1)
    return cand, th1, th2, rot, trans


def relax(x: np.ndarray, current: float, fraction: float, bound: float, above: bool) -> float:
    """A threshold moved just far enough (never past ``bound``, never tightened) that ``fraction`` of the anchors
    pass it: anchor i passes iff ``x[i] > t`` (``above``) or ``x[i] < t``, ``x[i]`` its best candidate's value
    (-inf / inf where it has none). Rounded outward to 0.01."""
    passing = np.mean(x > current) if above else np.mean(x < current)
    if passing >= fraction or not len(x):
        return current
    if above:
        t = float(np.quantile(np.where(np.isfinite(x), x, -1e9), 1.0 - fraction))
        return float(np.clip(np.floor(t * 100.0 - 1e-6) / 100.0, bound, current))
    t = float(np.quantile(np.where(np.isfinite(x), x, 1e9), fraction))
    return float(np.clip(np.ceil(t * 100.0 + 1e-6) / 100.0, current, bound))


NNNET_BOUNDS = {"max_overlap": 0.98, "min_overlap": 0.05}


def adapted_nnnet(lo: np.ndarray, hi: np.ndarray, dup: np.ndarray, cfg: NNNetPairConfig) -> tuple[float, float]:
    """(min_overlap, max_overlap) for one scene: the configured ones where ``min_frame_fraction`` of its frames
    have a valid partner, else max_overlap raised (close, overlapping frames: a small or slow capture) and then
    min_overlap lowered (wide baselines) as far as ``relax`` needs, within ``NNNET_BOUNDS``."""
    if not cfg.adapt:
        return cfg.min_overlap, cfg.max_overlap
    f = cfg.min_frame_fraction
    best_hi = np.min(np.where((lo >= cfg.min_overlap) & ~dup, hi, np.inf), axis=1)
    max_overlap = relax(best_hi, cfg.max_overlap + 1e-9, f, NNNET_BOUNDS["max_overlap"], above=False)
    max_overlap = cfg.max_overlap if max_overlap <= cfg.max_overlap + 1e-9 else max_overlap
    best_lo = np.max(np.where((hi <= max_overlap) & ~dup, lo, -np.inf), axis=1)
    min_overlap = relax(best_lo, cfg.min_overlap - 1e-9, f, NNNET_BOUNDS["min_overlap"], above=True)
    min_overlap = cfg.min_overlap if min_overlap >= cfg.min_overlap - 1e-9 else min_overlap
    return min_overlap, max_overlap


def make_nnnet_pairs(scenes: dict[str, Scene], cfg: NNNetPairConfig = NNNetPairConfig(), progress: bool = True,
                     query_split: str = "train") -> PairList:
    """NN-Net-style pairs: per training frame, partners with sufficiently overlapping views.

    Valid partners overlap at least ``min_overlap`` in both directions, not both
    above ``max_overlap``, and are not near-duplicates (closer than
    ``min_translation_m`` *and* less rotated than ``min_rotation_deg``). Among the
    valid ones, partners are drawn with weights inverse to the density of their
    (translation, rotation) bin, so the relative-pose distribution is broad;
    ``near_pairs_per_frame`` more are drawn the same way among the valid partners within
    ``near_max_translation_m``.
    The frame itself is the query (img2), the partner the database image (img1).
    ``query_split="test"`` makes held-out validation pairs: test frames as queries,
    training frames as database images.
    """
    rng = np.random.default_rng(cfg.seed)
    db, query, names, why = [], [], [], []
    db_frames, q_frames, overlaps = [], [], []
    for name, scene in scenes.items():
        depths = training_depths(scene, cfg.stride, cfg.assumed_depth_m, progress)
        anchors = scene.frames(query_split)
        anchor_depths = None
        if query_split != "train":
            anchor_depths = scene_depths(scene, cfg.stride, cfg.assumed_depth_m, progress, frames=anchors)
        cand, th1, th2, rot, trans = candidate_stats(scene, depths, rng, cfg.candidates, cfg.stride, progress,
                                                      anchors=None if query_split == "train" else anchors,
                                                      anchor_depths=anchor_depths)
        lo = np.minimum(th1, th2)
        hi = np.maximum(th1, th2)
        dup = (trans < cfg.min_translation_m) & (rot < cfg.min_rotation_deg)
        min_overlap, max_overlap = adapted_nnnet(lo, hi, dup, cfg)
        if (min_overlap, max_overlap) != (cfg.min_overlap, cfg.max_overlap):
            at = int(np.sum(np.any((lo >= cfg.min_overlap) & (hi <= cfg.max_overlap) & ~dup, axis=1)))
            changes = [f"{k} {a:g} -> {b:g}" for k, a, b in (("min_overlap", cfg.min_overlap, min_overlap),
                                                             ("max_overlap", cfg.max_overlap, max_overlap)) if a != b]
            note(f"note: {name}: NN-Net thresholds adapted to the scene: {', '.join(changes)} (at the configured ones "
                 f"{at} of {len(anchors)} frames had a partner; nnnet.adapt=false keeps them)")
        valid = (lo >= min_overlap) & (hi <= max_overlap) & ~dup
        if not valid.any():  # said if no scene has any (validation pairs may lack one scene's)
            why.append(_no_pairs(scene, len(anchors), cand.shape[1], lo, hi, valid, min_overlap, max_overlap, cfg))
        near = valid & (trans <= cfg.near_max_translation_m)
        # Inverse-density weights over a 2D histogram of (|t|, rotation) among valid candidates.
        t_bins = np.quantile(trans[valid], np.linspace(0, 1, 6)[1:-1]) if valid.any() else np.zeros(4)
        r_bins = np.quantile(rot[valid], np.linspace(0, 1, 6)[1:-1]) if valid.any() else np.zeros(4)
        cell = np.digitize(trans, t_bins) * 5 + np.digitize(rot, r_bins)
        counts = np.bincount(cell[valid], minlength=25).astype(np.float64)
        for i, f in enumerate(anchors):
            for j in _partners(rng, valid[i], near[i], counts[cell[i]], cfg):
                partner = scene.train[cand[i, j]]
                db.append(partner.name)
                query.append(f.name)
                names.append(name)
                db_frames.append(partner)
                q_frames.append(f)
                overlaps.append(lo[i, j])
    if not db:
        raise DatasetError("; ".join(why) or "no valid NN-Net pairs: there are no frames to pair")
    t, q = pair_labels(db_frames, q_frames)
    return PairList(db, query, names, t, q, np.asarray(overlaps, np.float64))


def _partners(rng: np.random.Generator, valid: np.ndarray, near: np.ndarray, weight_of: np.ndarray,
              cfg: NNNetPairConfig) -> np.ndarray:
    """One anchor's partners (candidate columns): ``pairs_per_frame`` valid ones drawn with inverse-density weights
    (``weight_of``: each candidate's bin count), then ``near_pairs_per_frame`` more among the near ones not drawn."""
    ok = np.nonzero(valid)[0]
    if len(ok) == 0:
        return ok
    w = 1.0 / weight_of[ok]
    pick = rng.choice(ok, min(cfg.pairs_per_frame, len(ok)), replace=False, p=w / w.sum())
    if cfg.near_pairs_per_frame:
        close = np.setdiff1d(np.nonzero(near)[0], pick)
        if len(close):
            wc = 1.0 / weight_of[close]
            pick = np.concatenate([pick, rng.choice(close, min(cfg.near_pairs_per_frame, len(close)),
                                                    replace=False, p=wc / wc.sum())])
    return pick


def _no_pairs(scene: Scene, n_anchors: int, n_candidates: int, lo, hi, valid, min_overlap: float, max_overlap: float,
              cfg: NNNetPairConfig) -> str:
    """Why a scene gave no NN-Net pair: how many candidates passed each threshold in turn."""
    return (f"{scene.root}: no valid NN-Net pairs among {n_anchors} frames x {n_candidates} candidates: "
            f"{int(np.sum(lo >= min_overlap))} overlap by at least nnnet.min_overlap={min_overlap:g} both ways, "
            f"{int(np.sum((lo >= min_overlap) & (hi <= max_overlap)))} of those not both above nnnet.max_overlap="
            f"{max_overlap:g}, {int(np.sum(valid))} not near-duplicates (nnnet.min_translation_m="
            f"{cfg.min_translation_m:g}, nnnet.min_rotation_deg={cfg.min_rotation_deg:g})"
            + (f"; {len(scene.train)} training frames are too few to train on: a capture needs at least "
               f"{MIN_TRAIN_FRAMES}" if len(scene.train) < MIN_TRAIN_FRAMES else ""))
