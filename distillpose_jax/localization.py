"""Localization: load a trained model, build a descriptor database, and localize queries.

Notebook use::

    from distillpose_jax import localize, Database, load_model
    model = load_model("runs/finetune-PL+PA+H")
    db = Database.load("redkitchen.db.npz", model)      # or build_database(model, frames)
    pose = localize(rgb_uint8_image, db)                # pose.t, pose.q, pose.index, pose.name, pose.distance

``localize`` is one jitted function per (model, database shape): encode the
query, L2 nearest neighbour over the database descriptors (matrix-product form
with precomputed norms), the relative pose head on [f_db, f_q], and composition
with the neighbour's absolute pose. ``method='nnnet'`` runs NN-Net's inference
instead (k = 5 neighbours and pose filtering, ``distillpose_jax.nnnet``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax import geometry as G
from distillpose_jax.config import Config, from_dict, to_dict
from distillpose_jax.models import LayerwiseModel

DB_FORMAT = "distillpose-db-v1"


class LocalizeError(ValueError):
    """Bad query, database or model combination; the message says which and why."""


# ------------------------------------------------------------------ models

@dataclasses.dataclass
class LoadedModel:
    """A trained model ready for inference, at one layer (1 for distilled models)."""

    model: Any
    variables: dict
    image_size: int
    frame: str
    layer: int
    kind: str  # "distilled" or "layerwise"
    name: str
    workdir: str = ""
    _fingerprint: str | None = None

    @property
    def descriptor_dim(self) -> int:
        return (64, 128, 256, 512)[self.layer - 1]

    @property
    def fingerprint(self) -> str:
        """Hash of the weights and the layer: a database is only valid for the model that made it."""
        if self._fingerprint is None:
            h = hashlib.sha1(f"{self.kind}:{self.layer}:{self.image_size}:{self.frame}".encode())
            for leaf in jax.tree_util.tree_leaves(self.variables):
                h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
            self._fingerprint = h.hexdigest()[:16]
        return self._fingerprint

    # jitted pieces, cached per (model, layer)
    def embed(self, images) -> jax.Array:
        return _embed_fn(self.model, self.layer)(self.variables, images)

    @property
    def maps_single_images(self) -> bool:
        """Whether ``embed_many`` maps single images under ``lax.map`` rather than running the batch.

        Measured with ``bin/benchmark`` (2 CPU cores, batch 32): only the stage-1 encoder on large maps
        gains (224x224: 89 against 36 images/s, XLA:CPU running that batched convolution on one core);
        at 32x32 and for the full ResNet34 the batch is faster (32x32 layerwise: 406 against 96 images/s).
        """
        return jax.default_backend() == "cpu" and self.layer == 1 and self.image_size >= 128

    def embed_many(self, images) -> jax.Array:
        """Descriptors of a large batch, batched or image by image (see ``maps_single_images``); identical results."""
        if self.maps_single_images:
            return _embed_map_fn(self.model, self.layer)(self.variables, images)
        return self.embed(images)

    def onnx_encoder(self):
        """An ONNX Runtime session of this model's encoder (exported once per fingerprint into the cache).

        Needs jax2onnx and onnxruntime (the ``export`` extra). Outputs match JAX within 1e-4 (tested).
        """
        if getattr(self, "_ort", None) is None:
            import onnxruntime as ort

            from distillpose_jax.data.defaults import cache_root

            path = cache_root() / "onnx" / f"{self.fingerprint}-L{self.layer}.onnx"
            if not path.is_file():
                from jax2onnx import to_onnx

                path.parent.mkdir(parents=True, exist_ok=True)
                m, v, layer = self.model, self.variables, self.layer
                tmp = path.with_suffix(".partial.onnx")
                to_onnx(lambda x: m.apply(v, x, layer, method=type(m).embed_at), [("B", self.image_size, self.image_size, 3)],
                        return_mode="file", output_path=str(tmp), input_names=["images"], output_names=["descriptor"])
                tmp.rename(path)
            opts = ort.SessionOptions()
            opts.log_severity_level = 3
            object.__setattr__(self, "_ort", ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"]))
        return self._ort

    def embed_onnx(self, images) -> np.ndarray:
        """Descriptors computed by the ONNX Runtime session (``onnx_encoder``) of preprocessed images."""
        return self.onnx_encoder().run(None, {"images": np.asarray(images, np.float32)})[0]

    def relative(self, f_db, f_q):
        return _relative_fn(self.model, self.layer)(self.variables, f_db, f_q)


@functools.lru_cache(maxsize=None)
def _embed_fn(model, layer):
    return jax.jit(lambda v, x: model.apply(v, x, layer, method=type(model).embed_at))


@functools.lru_cache(maxsize=None)
def _embed_map_fn(model, layer):
    one = lambda v, im: model.apply(v, im[None], layer, method=type(model).embed_at)[0]  # noqa: E731
    return jax.jit(lambda v, x: jax.lax.map(lambda im: one(v, im), x))


@functools.lru_cache(maxsize=None)
def _relative_fn(model, layer):
    return jax.jit(lambda v, a, b: model.apply(v, a, b, layer, method=type(model).pose_at))


def save_variables(workdir: str | Path, variables: dict, cfg: Config, source: str = "", aux: str | None = None) -> None:
    """Store distilled variables as a loadable workdir (``bin/train --stage distill``)."""
    from distillpose_jax.train.loop import checkpoint_manager

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    info = {"stage": "distilled", "aux": aux, "homoscedastic": False, "config": to_dict(cfg), "source": source,
            "name": "L1 (distilled)"}
    (workdir / "run.json").write_text(json.dumps(info, indent=1) + "\n")
    mgr = checkpoint_manager(workdir)
    import orbax.checkpoint as ocp

    state = {"params": {"model": variables["params"]}, "batch_stats": variables["batch_stats"]}
    mgr.save(0, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                        meta=ocp.args.JsonSave({"stage": "distilled", "step": 0})), force=True)
    mgr.wait_until_finished()
    mgr.close()


def load_model(workdir: str | Path, layer: int | None = None) -> LoadedModel:
    """Load the latest checkpoint of a workdir (pretrain, distilled or finetune) for inference."""
    from distillpose_jax.train.loop import distilled_model, restore_raw

    workdir = Path(workdir)
    run_file = workdir / "run.json"
    if not run_file.is_file():
        raise LocalizeError(f"{workdir}: not a training workdir (no run.json)")
    info = json.loads(run_file.read_text())
    cfg = from_dict(Config, info["config"])
    raw, _ = restore_raw(workdir)
    variables = {"params": raw["params"]["model"], "batch_stats": raw["batch_stats"]}
    if info["stage"] == "pretrain":
        model = LayerwiseModel(head_hidden=(cfg.model.head_hidden,) * 4)
        kind, layer = "layerwise", layer or 1
        name = f"L{layer} (PL)"
    else:
        model = distilled_model(cfg, info.get("aux"))
        kind = "distilled"
        if layer not in (None, 1):
            raise LocalizeError(f"{workdir}: a distilled model has only layer 1")
        layer = 1
        name = info.get("name", "L1")
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    return LoadedModel(model, variables, cfg.data.image_size, cfg.data.frame, layer, kind, name, str(workdir))


# ------------------------------------------------------------------ images

def preprocess(images, size: int) -> np.ndarray:
    """uint8 RGB (H, W, 3) or (B, H, W, 3) of any size -> resized (B, size, size, 3) uint8, as in training.

    A float array already at (.., size, size, 3) with values in [0, 255] is taken as preprocessed.
    """
    from distillpose_jax.data.pipeline import resize_for_network

    arr = np.asarray(images)
    if arr.ndim not in (3, 4):
        raise LocalizeError(f"a query must be an RGB image (H, W, 3) or a stack (B, H, W, 3), got shape {arr.shape}")
    if arr.shape[-1] != 3:
        raise LocalizeError(f"a query must have 3 (RGB) channels, got {arr.shape[-1]} (shape {arr.shape})")
    batch = arr if arr.ndim == 4 else arr[None]
    if batch.shape[0] == 0:
        raise LocalizeError("empty batch of queries")
    if arr.dtype == np.uint8:
        if batch.shape[1:3] == (size, size):
            return batch
        return np.stack([resize_for_network(im, size) for im in batch])
    if np.issubdtype(arr.dtype, np.floating):
        if batch.shape[1:3] != (size, size):
            raise LocalizeError(f"a float query is taken as preprocessed and must be {size}x{size}, got {batch.shape[1:3]}; "
                                "pass uint8 RGB to have it resized")
        if not np.all(np.isfinite(batch)):
            raise LocalizeError("query has non-finite values")
        return batch.astype(np.float32)
    raise LocalizeError(f"a query must be uint8 RGB (or float32 in [0, 255], preprocessed), got dtype {arr.dtype}")


# ------------------------------------------------------------------ database

@dataclasses.dataclass
class Database:
    """Reference frames: descriptors (N, D), absolute poses (t, q), names, scene, and the model fingerprint."""

    descriptors: np.ndarray
    t: np.ndarray
    q: np.ndarray
    names: list[str]
    scene: str
    fingerprint: str
    layer: int = 1
    model: LoadedModel | None = dataclasses.field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.names)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": DB_FORMAT, "scene": self.scene, "fingerprint": self.fingerprint, "layer": self.layer,
                "names": list(self.names)}
        with open(path, "wb") as f:
            np.savez(f, descriptors=self.descriptors.astype(np.float32), t=self.t.astype(np.float64),
                     q=self.q.astype(np.float64), meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
        return path

    @classmethod
    def load(cls, path: str | Path, model: LoadedModel | None = None) -> "Database":
        path = Path(path)
        if not path.is_file():
            raise LocalizeError(f"{path}: database file not found")
        try:
            with np.load(path) as z:
                meta = json.loads(z["meta"].tobytes().decode())
                desc, t, q = z["descriptors"], z["t"], z["q"]
        except (KeyError, ValueError, OSError) as e:
            raise LocalizeError(f"{path}: not a distillpose database ({e})") from None
        if meta.get("format") != DB_FORMAT:
            raise LocalizeError(f"{path}: unknown database format {meta.get('format')!r}")
        n = len(meta["names"])
        if desc.ndim != 2 or desc.shape[0] != n or t.shape != (n, 3) or q.shape != (n, 4):
            raise LocalizeError(f"{path}: inconsistent shapes: descriptors {desc.shape}, t {t.shape}, q {q.shape}, {n} names")
        if not (np.all(np.isfinite(desc)) and np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise LocalizeError(f"{path}: database has non-finite descriptors or poses")
        db = cls(desc, t, q, meta["names"], meta["scene"], meta["fingerprint"], meta.get("layer", 1))
        if model is not None:
            db.attach(model, where=str(path))
        return db

    def attach(self, model: LoadedModel, where: str = "database") -> "Database":
        if self.descriptors.shape[1] != model.descriptor_dim:
            raise LocalizeError(f"{where}: descriptors are {self.descriptors.shape[1]}-d, the model's layer "
                                f"{model.layer} gives {model.descriptor_dim}-d")
        if self.fingerprint != model.fingerprint:
            raise LocalizeError(f"{where}: built by model {self.fingerprint}, but the model in use is "
                                f"{model.fingerprint} ({model.name}); rebuild it with bin/build-db")
        self.model = model
        return self


def build_database(model: LoadedModel, frames_or_images, poses=None, names: Sequence[str] | None = None,
                   scene: str = "", batch_size: int = 64, progress: bool = True, store=None) -> Database:
    """Encode reference frames (``Frame`` objects, or uint8 images with ``poses`` = (t, q)) in batches.

    Batches are sharded across all devices. ``store``: an ``ImageStore`` holding the frames at the model's
    input size; frames are then read from its memmap instead of decoding their PNGs (same resize, same pixels).
    """
    from tqdm.auto import tqdm

    from distillpose_jax import parallel
    from distillpose_jax.data.sevenscenes import Frame, load_color

    items = list(frames_or_images) if not isinstance(frames_or_images, np.ndarray) else frames_or_images
    if len(items) == 0:
        raise LocalizeError("cannot build a database from no frames")
    is_frames = isinstance(items[0], Frame)
    if is_frames:
        t = np.stack([f.t for f in items])
        q = np.stack([f.q for f in items])
        names = [f.name for f in items]
        scene = scene or items[0].scene
    else:
        if poses is None:
            raise LocalizeError("images need poses=(t (N, 3), q (N, 4))")
        t, q = (np.asarray(a, np.float64) for a in poses)
        names = list(names) if names is not None else [str(i) for i in range(len(items))]
    mesh = parallel.make_mesh()
    n_dev = mesh.devices.size
    batch_size = max(n_dev, batch_size // n_dev * n_dev)
    sharding = parallel.batch_sharded(mesh)
    from_store = is_frames and store is not None and store.size == model.image_size
    out = []
    for start in tqdm(range(0, len(items), batch_size), desc=f"building database{' ' + scene if scene else ''}",
                      unit="batch", disable=not progress, file=sys.stderr):
        chunk = items[start : start + batch_size]
        if from_store:
            imgs = np.asarray(store.images[store.frames_rows(chunk)])
        else:
            imgs = np.stack([load_color(f.color_path) for f in chunk]) if is_frames else np.asarray(chunk)
        imgs = preprocess(imgs, model.image_size)
        n = len(imgs)
        if n < batch_size:  # pad to a fixed shape: one compilation
            imgs = np.concatenate([imgs, np.repeat(imgs[-1:], batch_size - n, 0)])
        out.append(np.asarray(model.embed_many(jax.device_put(imgs, sharding)))[:n])
    return Database(np.concatenate(out).astype(np.float32), t, q, list(names), scene, model.fingerprint, model.layer, model)


# ------------------------------------------------------------------ localize

@dataclasses.dataclass
class Pose:
    """Result of ``localize``: absolute pose, and the neighbour it came from. Arrays are batched for stacks."""

    t: np.ndarray
    q: np.ndarray
    index: np.ndarray
    name: Any
    distance: np.ndarray
    neighbour_t: np.ndarray
    neighbour_q: np.ndarray

    def matrix(self) -> np.ndarray:
        return np.asarray(G.tq_to_pose(self.t, self.q))


def squared_distances(f_q, desc, desc_sq_norms, f_sq=None):
    """(Q, N) squared L2 distances in matrix-product form: ||f - d||^2 = ||f||^2 - 2 f.d + ||d||^2."""
    f_sq = jnp.sum(f_q * f_q, -1) if f_sq is None else f_sq
    return f_sq[:, None] - 2.0 * f_q @ desc.T + desc_sq_norms[None]


def nearest_neighbours(f_q, desc, desc_sq_norms, k: int = 1):
    """Exact L2 k-NN over ``squared_distances``."""
    d2 = squared_distances(f_q, desc, desc_sq_norms)
    if k == 1:
        idx = jnp.argmin(d2, axis=-1)[:, None]
    else:
        idx = jax.lax.top_k(-d2, k)[1]
    dist = jnp.sqrt(jnp.maximum(jnp.take_along_axis(d2, idx, -1), 0.0))
    return idx, dist


SEARCH_BLOCK_ENTRIES = 1 << 24  # query x database distances held at once (64 MiB of float32)


def search_chunk(num_queries: int, block_entries: int = SEARCH_BLOCK_ENTRIES, min_chunk: int = 4096) -> int:
    """Database rows per block so that (queries, rows) distances stay within ``block_entries``.

    Measured here (2 CPU cores, N = 1e6, 64-d): 1,000 queries take 2.35 s in 16k-row blocks against
    6.5 s as one (1000, N) product; one query takes 16-20 ms at any block size from 4k rows to all of N.
    """
    return max(min_chunk, block_entries // max(int(num_queries), 1))


def nearest_neighbours_chunked(f_q, desc, desc_sq_norms, chunk: int | None = None):
    """Exact 1-NN over a large database in blocks of ``chunk`` rows, so memory stays at (queries, chunk).

    ``chunk`` defaults to ``search_chunk(len(f_q))``. Returns (index (Q,), distance (Q,)); ties go to the
    lowest index, as with a single argmin.
    """
    return _nearest_chunked(f_q, desc, desc_sq_norms, chunk or search_chunk(f_q.shape[0]))


@functools.partial(jax.jit, static_argnames=("chunk",))
def _nearest_chunked(f_q, desc, desc_sq_norms, chunk: int):
    n = desc.shape[0]
    if n <= chunk:
        idx, dist = nearest_neighbours(f_q, desc, desc_sq_norms, 1)
        return idx[:, 0], dist[:, 0]
    f_sq = jnp.sum(f_q * f_q, -1)

    def update(carry, d, s, offset):
        best_d, best_i = carry
        d2 = squared_distances(f_q, d, s, f_sq)
        i = jnp.argmin(d2, -1)
        v = jnp.take_along_axis(d2, i[:, None], -1)[:, 0]
        better = v < best_d  # strict: an earlier block keeps a tie
        return jnp.where(better, v, best_d), jnp.where(better, i + offset, best_i)

    # Slices in place: padding the database to whole blocks copied all of it on every call (one query
    # over 1e6 entries took 87 ms that way, 16 ms this way).
    def block(k, carry):
        start = k * chunk
        return update(carry, jax.lax.dynamic_slice_in_dim(desc, start, chunk),
                      jax.lax.dynamic_slice_in_dim(desc_sq_norms, start, chunk), start)

    n_full = n // chunk
    carry = (jnp.full(f_q.shape[:1], jnp.inf), jnp.zeros(f_q.shape[:1], jnp.int32))
    carry = jax.lax.fori_loop(0, n_full, block, carry)
    if n > n_full * chunk:
        start = n_full * chunk
        carry = update(carry, desc[start:], desc_sq_norms[start:], start)
    best_d, best_i = carry
    return best_i, jnp.sqrt(jnp.maximum(best_d, 0.0))


@functools.lru_cache(maxsize=None)
def _localize_fn(model, layer: int, frame: str, encode: bool = True):
    def fn(variables, images, desc, desc_sq, db_t, db_q):
        f_q = model.apply(variables, images, layer, method=type(model).embed_at) if encode else images
        idx, dist = nearest_neighbours(f_q, desc, desc_sq, 1)
        idx, dist = idx[:, 0], dist[:, 0]
        t_rel, q_rel = model.apply(variables, desc[idx], f_q, layer, method=type(model).pose_at)
        t, q = G.compose_pose(db_t[idx], db_q[idx], t_rel, q_rel, frame=frame)
        return t, q, idx, dist

    return jax.jit(fn)


def _db_arrays(db: Database):
    cache = getattr(db, "_device_arrays", None)
    if cache is None:
        desc = jnp.asarray(db.descriptors, jnp.float32)
        cache = (desc, jnp.sum(desc * desc, -1), jnp.asarray(db.t, jnp.float32), jnp.asarray(db.q, jnp.float32))
        object.__setattr__(db, "_device_arrays", cache)
    return cache


def localize(query, db: Database, method: str = "distillpose", model: LoadedModel | None = None,
             backend: str = "jax") -> Pose:
    """Absolute camera pose of one query (H, W, 3) or a stack (B, H, W, 3) against ``db``.

    ``method='distillpose'`` (default): one neighbour, P_layer, no filtering.
    ``method='nnnet'``: NN-Net's 5 neighbours and pose filtering (use a layer-4 database of a pretrained model).
    ``backend='onnx'`` runs the encoder with ONNX Runtime (faster on CPU, see the benchmark) and the
    search, head and composition in JAX (for either method); ``'jax'`` (default) is the reference.
    """
    model = model or db.model
    if model is None:
        raise LocalizeError("the database has no model attached: Database.load(path, model) or build_database(model, ...)")
    if len(db) == 0:
        raise LocalizeError("the database is empty")
    if db.model is not model:
        db.attach(model)
    single = np.asarray(query).ndim == 3
    imgs = preprocess(query, model.image_size)
    if backend not in ("jax", "onnx"):
        raise LocalizeError(f"backend must be 'jax' or 'onnx', got {backend!r}")
    if method == "nnnet":
        from distillpose_jax.nnnet import localize_nnnet

        out = localize_nnnet(imgs, db, model, backend=backend)
    elif method == "distillpose":
        encode = backend == "jax"
        fn = _localize_fn(model.model, model.layer, model.frame, encode)
        x = imgs if encode else model.embed_onnx(imgs)
        t, q, idx, dist = (np.asarray(a) for a in fn(model.variables, x, *_db_arrays(db)))
        out = Pose(t, q, idx, [db.names[i] for i in idx], dist, db.t[idx], db.q[idx])
    else:
        raise LocalizeError(f"method must be 'distillpose' or 'nnnet', got {method!r}")
    if single:
        out = Pose(out.t[0], out.q[0], out.index[0], out.name[0], out.distance[0], out.neighbour_t[0], out.neighbour_q[0])
    return out


def localize_batch(queries, db: Database, method: str = "distillpose", model: LoadedModel | None = None) -> Pose:
    """``localize`` on a stack (B, H, W, 3); always returns batched arrays."""
    q = np.asarray(queries)
    if q.ndim != 4:
        raise LocalizeError(f"localize_batch takes a stack (B, H, W, 3), got shape {q.shape}")
    return localize(q, db, method, model)
