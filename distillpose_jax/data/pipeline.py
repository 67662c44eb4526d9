"""Input pipeline: a memory-mapped image cache, pair/quadruplet sources, a resumable sampler, augmentation.

* ``ImageStore`` decodes every frame once with OpenCV, resizes it to the network
  size (INTER_AREA) and keeps the uint8 images in one memory-mapped file under
  the cache folder, keyed by dataset and size; later epochs (and later runs)
  touch no PNG.
* ``PairSource`` / ``QuadSource`` are random-access: ``batch(indices, epoch)``
  gathers rows of the store and builds the labels (relative pose; alpha, d1, d2).
  The pair swap (exact inverse label) is decided per example from
  (seed, epoch, index) in numpy.
* ``EpochSampler``: a pure function of (seed, epoch, step), so the position in an
  epoch is two integers and resuming is exact.
* Photometric augmentation (colour jitter and Gaussian blur) runs on the device
  inside the jitted train step (``augment_images``), keyed per example by
  (seed, epoch, index): the host only gathers uint8 rows.

Why not grain: the source is already random-access (a memmap), the sampler is
the two lines of ``EpochSampler``, and gathering a batch is a memcpy far above the
train step's rate (``bin/benchmark``, docs/benchmarks.md), so worker processes would
add start-up cost and nothing else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from distillpose_jax.infra import atomic
from distillpose_jax import geometry
from distillpose_jax.data.defaults import cache_root
from distillpose_jax.data.images import network_images, pad_rows, resize_for_network  # noqa: F401 (also from here)
from distillpose_jax.data.pairs import KINDS, PairList, Quadruplets, pair_labels
from distillpose_jax.data.sevenscenes import DatasetError, Frame, Scene, checked_color


def _file_stamp(path) -> str:
    try:
        st = os.stat(path)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the colour image ({e.strerror})") from None
    return f"{st.st_size}:{st.st_mtime_ns}"


def _frame_key(f: Frame) -> str:
    return f"{f.scene}{f.name}"


class ImageStore:
    """uint8 (N, S, S, 3) images of a dataset at one size, memory-mapped from the cache."""

    def __init__(self, scenes: dict[str, Scene], size: int, cache_dir: str | Path | None = None, progress: bool = True):
        frames = [f for sc in scenes.values() for f in sc.train + sc.test]
        if not frames:
            raise DatasetError("no frames to cache")
        self.size = int(size)
        self.keys = [_frame_key(f) for f in frames]
        self.index = {k: i for i, k in enumerate(self.keys)}
        # Keyed by the files' sizes and modification times too: a regenerated or corrected PNG is decoded
        # again instead of being served stale from the cache.
        stats = [_file_stamp(f.color_path) for f in frames]
        ident = json.dumps([str(Path(sc.root).resolve()) for sc in scenes.values()] + self.keys + stats
                           + [self.size]).encode()
        folder = Path(cache_dir) if cache_dir else cache_root() / "images"
        self.path = folder / f"{hashlib.sha1(ident).hexdigest()[:16]}-{self.size}.u8"
        shape = (len(frames), self.size, self.size, 3)
        expected = int(np.prod(shape))
        if self.path.is_file() and self.path.stat().st_size != expected:  # truncated or foreign: rebuild
            print(f"warning: {self.path}: image cache has {self.path.stat().st_size} bytes, expected {expected}; "
                  "rebuilding it", file=sys.stderr)
            self.path.unlink()
        if not self.path.is_file():
            sizes = {sc.name: (sc.intrinsics.height, sc.intrinsics.width) for sc in scenes.values()}
            self._build(frames, shape, progress, sizes)
        self.images = np.memmap(self.path, np.uint8, "r", shape=shape)

    def _build(self, frames: Sequence[Frame], shape, progress: bool, sizes: dict | None = None) -> None:
        # Each builder writes its own temporary (two trainings building one cold cache never share a half-written
        # file), reserved up front so that a full disk is an error here and not a Bus error inside the memmap;
        # the rename publishes only a complete cache (two builders write identical bytes; the last rename wins).
        with atomic.atomic_path(self.path) as tmp:
            atomic.preallocate(tmp, int(np.prod(shape)))
            arr = np.memmap(tmp, np.uint8, "r+", shape=shape)
            for i, f in enumerate(tqdm(frames, desc=f"caching images at {self.size}x{self.size}", unit="img",
                                       disable=not progress, file=sys.stderr)):
                arr[i] = resize_for_network(checked_color(f, sizes), self.size)
            arr.flush()
            del arr

    def rows(self, scenes: Sequence[str], names: Sequence[str], where: str = "list") -> np.ndarray:
        """Rows of (scene, frame name) pairs; an unknown frame is an error naming ``where``."""
        try:
            return np.array([self.index[s + n] for s, n in zip(scenes, names)], np.int64)
        except KeyError as e:
            raise DatasetError(f"{where}: frame {e.args[0]} is not in the dataset") from None

    def frames_rows(self, frames: Sequence[Frame]) -> np.ndarray:
        return np.array([self.index[_frame_key(f)] for f in frames], np.int64)


def example_seeds(seed: int, epoch: int, indices: np.ndarray) -> np.ndarray:
    """Per-example uint32 seeds from (seed, epoch, index): the key of all randomness of an example."""
    mixed = (np.uint64(seed) * np.uint64(0x9E3779B1) + np.uint64(epoch) * np.uint64(0x85EBCA77)
             + np.asarray(indices, np.uint64) * np.uint64(0xC2B2AE3D))
    mixed ^= mixed >> np.uint64(29)
    return (mixed & np.uint64(0xFFFFFFFF)).astype(np.uint32)


def swap_flags(seed: int, epoch: int, indices: np.ndarray) -> np.ndarray:
    return (example_seeds(seed + 7919, epoch, indices) & 1).astype(bool)


@dataclasses.dataclass
class PairSource:
    """NN-Net pairs as rows of an ImageStore with world- (or camera-) frame labels."""

    store: ImageStore
    db_rows: np.ndarray
    q_rows: np.ndarray
    t: np.ndarray
    q: np.ndarray
    frame: str = "world"
    swap: bool = True
    seed: int = 0

    @classmethod
    def from_pairs(cls, store: ImageStore, pairs: PairList, scenes: dict[str, Scene], frame: str = "world",
                   swap: bool = True, seed: int = 0, where: str = "pair list") -> "PairSource":
        db = store.rows(pairs.scenes, pairs.db, where)
        qr = store.rows(pairs.scenes, pairs.query, where)
        t, q = pairs.t, pairs.q
        if frame == "camera":  # the released format is world-frame; recompute from the poses
            by = {s: sc.by_name() for s, sc in scenes.items()}
            t, q = pair_labels([by[s][a] for s, a in zip(pairs.scenes, pairs.db)],
                               [by[s][b] for s, b in zip(pairs.scenes, pairs.query)], frame="camera")
        return cls(store, db, qr, np.asarray(t, np.float32), np.asarray(q, np.float32), frame, swap, seed)

    def __len__(self) -> int:
        return len(self.db_rows)

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, np.ndarray]:
        indices = np.asarray(indices)
        db, qr = self.db_rows[indices], self.q_rows[indices]
        t, q = self.t[indices], self.q[indices]
        if self.swap:
            flip = swap_flags(self.seed, epoch, indices)
            t_inv, q_inv = (np.asarray(a) for a in geometry.invert_relative_pose(t, q, frame=self.frame))
            db, qr = np.where(flip, qr, db), np.where(flip, db, qr)
            t = np.where(flip[:, None], t_inv, t)
            q = np.where(flip[:, None], q_inv, q)
        return {
            "img_db": self.store.images[db],
            "img_q": self.store.images[qr],
            "t": t.astype(np.float32),
            "q": q.astype(np.float32),
            "seed": example_seeds(self.seed, epoch, indices),
            "mask": np.ones(len(indices), np.float32),
        }


@dataclasses.dataclass
class QuadSource:
    """CamNet quadruplets: images (anchor, easy, medium, hard) and, per partner, pose/alpha/d1/d2 labels.

    The pose label of a partner p is the relative pose anchor -> p (anchor as the
    database image). ``swap`` flips the easy pair (which the pose loss uses) with
    its exact inverse label.
    """

    store: ImageStore
    rows: np.ndarray  # (N, 4): anchor, easy, medium, hard
    t: np.ndarray  # (N, 3, 3) per partner
    q: np.ndarray  # (N, 3, 4)
    alpha: np.ndarray  # (N, 3)
    d1: np.ndarray  # (N, 3) frustum distance anchor -> partner
    d2: np.ndarray  # (N, 3) partner -> anchor
    frame: str = "world"
    swap: bool = True
    seed: int = 0

    @classmethod
    def from_quadruplets(cls, store: ImageStore, quads: Quadruplets, scenes: dict[str, Scene], frame: str = "world",
                         swap: bool = True, seed: int = 0, where: str = "quadruplet list") -> "QuadSource":
        by = {s: sc.by_name() for s, sc in scenes.items()}

        def frames(names):
            try:
                return [by[s][n] for s, n in zip(quads.scenes, names)]
            except KeyError as e:
                raise DatasetError(f"{where}: names {e.args[0]!r}, which is not in the dataset") from None

        n = len(quads)
        rows = np.zeros((n, 4), np.int64)
        t = np.zeros((n, 3, 3), np.float32)
        q = np.zeros((n, 3, 4), np.float32)
        alpha = np.zeros((n, 3), np.float32)
        anchors = frames(quads.anchor)
        partners = {k: frames(quads.partner[k]) for k in KINDS}
        if n:
            rows[:, 0] = store.frames_rows(anchors)
            ta, qa = np.stack([f.t for f in anchors]), np.stack([f.q for f in anchors])
        for j, k in enumerate(KINDS):
            if not n:
                break
            rows[:, 1 + j] = store.frames_rows(partners[k])
            tp, qp = np.stack([f.t for f in partners[k]]), np.stack([f.q for f in partners[k]])
            tr, qr = geometry.relative_pose(ta, qa, tp, qp, frame=frame)
            t[:, j], q[:, j] = np.asarray(tr), np.asarray(qr)
            alpha[:, j] = np.asarray(geometry.angular_distance(qa, qp))
        d1 = np.stack([1 - quads.theta1[k] for k in KINDS], -1).astype(np.float32).reshape(n, 3)
        d2 = np.stack([1 - quads.theta2[k] for k in KINDS], -1).astype(np.float32).reshape(n, 3)
        return cls(store, rows, t, q, alpha, d1, d2, frame, swap, seed)

    def __len__(self) -> int:
        return len(self.rows)

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, np.ndarray]:
        indices = np.asarray(indices)
        rows = self.rows[indices]
        t, q = self.t[indices].copy(), self.q[indices].copy()
        swap = swap_flags(self.seed, epoch, indices) if self.swap else np.zeros(len(indices), bool)
        t_inv, q_inv = (np.asarray(a) for a in geometry.invert_relative_pose(t[:, 0], q[:, 0], frame=self.frame))
        t[:, 0] = np.where(swap[:, None], t_inv, t[:, 0])
        q[:, 0] = np.where(swap[:, None], q_inv, q[:, 0])
        return {
            "images": self.store.images[rows.reshape(-1)].reshape(len(indices), 4, *self.store.images.shape[1:]),
            "t": t, "q": q, "alpha": self.alpha[indices], "d1": self.d1[indices], "d2": self.d2[indices],
            "swap": swap, "seed": example_seeds(self.seed, epoch, indices),
            "mask": np.ones(len(indices), np.float32),
        }


@dataclasses.dataclass(frozen=True)
class EpochSampler:
    """Deterministic shuffled batches: epoch e is ``permutation(n)`` seeded by (seed, e); the tail is dropped."""

    n: int
    batch_size: int
    seed: int = 0

    def __post_init__(self):
        if self.n < self.batch_size:  # an epoch of zero steps: fail before any training or checkpointing
            raise DatasetError(f"{self.n} training examples are fewer than one batch of {self.batch_size}: lower "
                               "the batch size (--set pretrain.batch_size=N or --set finetune.batch_size=N) or add data")

    @property
    def steps_per_epoch(self) -> int:
        return self.n // self.batch_size

    def indices(self, epoch: int, step: int) -> np.ndarray:
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return perm[step * self.batch_size : (step + 1) * self.batch_size]

    def position(self, global_step: int) -> tuple[int, int]:
        """(epoch, step in epoch) of a global step: what a checkpoint needs to resume the data exactly."""
        return divmod(global_step, self.steps_per_epoch)


def padded_batches(n: int, batch_size: int):
    """Eval batches covering 0..n-1 once: (indices padded by repetition, mask of real entries)."""
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(start + batch_size, n))
        mask = np.ones(batch_size, np.float32)
        mask[len(idx):] = 0
        yield pad_rows(idx, batch_size), mask


# ------------------------------------------------------------------ on-device augmentation

def _gray(x):
    return x[..., 0:1] * 0.299 + x[..., 1:2] * 0.587 + x[..., 2:3] * 0.114


def _augment_one(key, img, jitter: float, blur_prob: float):
    x = img.astype(jnp.float32)
    kb, kc, ks, korder, kblur, ksig = jax.random.split(key, 6)
    lo, hi = max(0.0, 1 - jitter), 1 + jitter
    b = jax.random.uniform(kb, (), minval=lo, maxval=hi)
    c = jax.random.uniform(kc, (), minval=lo, maxval=hi)
    s = jax.random.uniform(ks, (), minval=lo, maxval=hi)

    def brightness(x):
        return jnp.clip(x * b, 0, 255)

    def contrast(x):
        return jnp.clip((x - jnp.mean(_gray(x))) * c + jnp.mean(_gray(x)), 0, 255)

    def saturation(x):
        g = _gray(x)
        return jnp.clip((x - g) * s + g, 0, 255)

    # Like torchvision's ColorJitter, the three are applied in a random order.
    ops = [brightness, contrast, saturation]
    order = jax.random.permutation(korder, 3)
    for i in range(3):
        x = jax.lax.switch(order[i], ops, x)
    sigma = jax.random.uniform(ksig, (), minval=0.1, maxval=2.0)
    taps = jnp.arange(-3, 4, dtype=jnp.float32)
    k = jnp.exp(-0.5 * (taps / sigma) ** 2)
    k = k / jnp.sum(k)
    pad = jnp.pad(x, ((3, 3), (3, 3), (0, 0)), mode="edge")
    h, w = x.shape[:2]
    blurred = sum(k[i] * pad[i : i + h, 3:-3] for i in range(7))
    pad2 = jnp.pad(blurred, ((0, 0), (3, 3), (0, 0)), mode="edge")
    blurred = sum(k[i] * pad2[:, i : i + w] for i in range(7))
    return jnp.where(jax.random.uniform(kblur) < blur_prob, blurred, x)


def augment_images(seeds, images, jitter: float = 0.4, blur_prob: float = 0.5, salt: int = 0):
    """Colour jitter and Gaussian blur on (B, ..., H, W, 3) uint8 images; one key per example and image.

    ``seeds`` (B,) uint32 come from ``example_seeds``; returns float32 in [0, 255]
    (the models accept either). Deterministic in (seeds, salt).
    """
    lead = images.shape[1:-3]
    flat = images.reshape((-1,) + images.shape[-3:])
    per_image = int(np.prod(lead)) if lead else 1
    keys = jax.vmap(lambda s: jax.random.split(jax.random.fold_in(jax.random.key(salt), s), per_image))(seeds)
    out = jax.vmap(lambda k, im: _augment_one(k, im, jitter, blur_prob))(keys.reshape(-1), flat)
    return out.reshape(images.shape)
