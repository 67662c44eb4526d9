"""Trained models for inference: load a workdir, preprocess queries, the jitted encoder and head.

``load_model(workdir, layer)`` reads the workdir's ``run.json`` and latest checkpoint
(``distillpose_jax.checkpoint``) and returns a ``LoadedModel``: the Flax module, its
variables, the input size and relative-pose frame it was trained with, and a
fingerprint of its weights that databases are checked against.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax import checkpoint, row_names
from distillpose_jax.workdir import read_run
from distillpose_jax.data.images import resize_for_network
from distillpose_jax.infra.errors import LocalizeError  # noqa: F401 (inference.LocalizeError)
from distillpose_jax.deploy.onnx import cached_encoder_file, onnx_file_encoder, ort_session
from distillpose_jax.config import RESNET34_BLOCKS
from distillpose_jax.models import DistilledModel, LayerwiseModel, distilled_model, init_variables, layerwise_model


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
        return embed_fn(self.model, self.layer)(self.variables, images)

    @property
    def maps_single_images(self) -> bool:
        """Whether ``embed_many`` maps single images under ``lax.map`` rather than running the batch.

        Only on CPU, for the stage-1 encoder on large inputs: there XLA:CPU runs the batched stage-1
        convolution on one core, so image-by-image is faster; everywhere else the batch wins
        (``bin/benchmark`` measures both; figures in docs/benchmarks.md).
        """
        return jax.default_backend() == "cpu" and self.layer == 1 and self.image_size >= 128

    def embed_many(self, images) -> jax.Array:
        """Descriptors of a large batch, batched or image by image (see ``maps_single_images``); identical results."""
        if self.maps_single_images:
            return embed_map_fn(self.model, self.layer)(self.variables, images)
        return self.embed(images)

    def onnx_encoder(self):
        """An ONNX Runtime session of this model's encoder (exported once per fingerprint into the cache).

        Needs jax2onnx and onnxruntime (the ``export`` extra). Outputs match JAX within 1e-4 (tested).
        """
        if getattr(self, "_ort", None) is None:
            object.__setattr__(self, "_ort", ort_session(cached_encoder_file(self)))
        return self._ort

    def embed_onnx(self, images) -> np.ndarray:
        """Descriptors computed by the ONNX Runtime session (``onnx_encoder``) of preprocessed images."""
        return self.onnx_encoder().run(None, {"images": np.asarray(images, np.float32)})[0]

    def relative(self, f_db, f_q):
        return relative_fn(self.model, self.layer)(self.variables, f_db, f_q)


@functools.lru_cache(maxsize=None)
def embed_fn(model, layer):
    return jax.jit(lambda v, x: model.apply(v, x, layer, method=type(model).embed_at))


@functools.lru_cache(maxsize=None)
def embed_map_fn(model, layer):
    one = lambda v, im: model.apply(v, im[None], layer, method=type(model).embed_at)[0]  # noqa: E731
    return jax.jit(lambda v, x: jax.lax.map(lambda im: one(v, im), x))


@functools.lru_cache(maxsize=None)
def relative_fn(model, layer):
    return jax.jit(lambda v, a, b: model.apply(v, a, b, layer, method=type(model).pose_at))



def load_model(workdir: str | Path, layer: int | None = None) -> LoadedModel:
    """Load the latest checkpoint of a workdir (pretrain, distilled or finetune) for inference."""
    workdir = Path(workdir)
    if not (workdir / "run.json").is_file():
        raise LocalizeError(f"{workdir}: not a training workdir (no run.json)")
    if layer is not None and layer not in (1, 2, 3, 4):
        raise LocalizeError(f"{workdir}: layer must be 1, 2, 3 or 4, got {layer}")
    info, cfg = read_run(workdir)
    raw, _ = checkpoint.restore_raw(workdir)
    variables = {"params": raw["params"]["model"], "batch_stats": raw["batch_stats"]}
    if info["stage"] == "pretrain":
        model = layerwise_model(cfg)
        kind, layer = "layerwise", layer or 1
        name = row_names.pretrained(layer)
    else:
        model = distilled_model(cfg)
        kind = "distilled"
        if layer not in (None, 1):
            raise LocalizeError(f"{workdir}: a distilled model has only layer 1")
        layer = 1
        name = info.get("name", "L1")
    variables = jax.tree_util.tree_map(jnp.asarray, variables)
    return LoadedModel(model, variables, cfg.data.image_size, cfg.data.frame, layer, kind, name, str(workdir))


def random_model(kind: str, image_size: int, seed: int = 0, blocks: tuple[int, ...] = RESNET34_BLOCKS) -> LoadedModel:
    """A ``LoadedModel`` with random weights ('distilled' at layer 1, 'layerwise' at layer 4): benchmarks, tests.

    ``blocks``: the residual blocks per stage (``ModelConfig.stage_blocks``); a test that checks what the model
    is fed and returns, not ResNet34 itself, passes fewer (the full encoder's init compiles for about 20 s)."""
    model = DistilledModel(stage_blocks=blocks) if kind == "distilled" else LayerwiseModel(stage_blocks=blocks)
    v = init_variables(model, jax.random.key(seed), image_size)
    return LoadedModel(model, v, image_size, "world", 1 if kind == "distilled" else 4, kind, kind)


def encoder_for(model: LoadedModel, choice, name: str = "backend"):
    """images -> descriptors by ``choice``: None for 'jax' (the caller's jitted function encodes), the model's
    ONNX Runtime encoder for 'onnx', or the encoder ``bin/export`` wrote at a path (``encoder.int8.onnx``),
    refused if exported from another model. ``name``: the argument, as the caller's user wrote it."""
    if choice == "jax":
        return None
    if choice == "onnx":
        return model.embed_onnx
    if not isinstance(choice, (str, Path)) or not str(choice).endswith(".onnx"):
        raise LocalizeError(f"{name} must be 'jax', 'onnx' or the path of an exported encoder (.onnx), got {choice!r}")
    return onnx_file_encoder(choice, model.fingerprint)


def preprocess(images, size: int) -> np.ndarray:
    """uint8 RGB (H, W, 3) or (B, H, W, 3) of any size -> resized (B, size, size, 3) uint8, as in training.

    A float array already at (.., size, size, 3) with values in [0, 255] is taken as preprocessed.
    """
    arr = np.asarray(images)
    if arr.ndim not in (3, 4):
        raise LocalizeError(f"a query must be an RGB image (H, W, 3) or a stack (B, H, W, 3), got shape {arr.shape}")
    if arr.shape[-1] != 3:
        raise LocalizeError(f"a query must have 3 (RGB) channels, got {arr.shape[-1]} (shape {arr.shape})")
    batch = arr if arr.ndim == 4 else arr[None]
    if batch.shape[0] == 0:
        raise LocalizeError("empty batch of queries")
    if batch.shape[1] == 0 or batch.shape[2] == 0:
        raise LocalizeError(f"a query image has no pixels (shape {arr.shape})")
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
        if batch.size and float(batch.max()) <= 1.0 and float(batch.min()) >= 0.0:
            raise LocalizeError("a float query with values in [0, 1] looks like scaled RGB; models take [0, 255] "
                                "(multiply by 255, or pass uint8)")
        return batch.astype(np.float32)
    raise LocalizeError(f"a query must be uint8 RGB (or float32 in [0, 255], preprocessed), got dtype {arr.dtype}")

