"""ResNet34 stage encoders and the DistillPose heads (Flax linen, explicit variables).

Input contract of every model: RGB images, NHWC, values in [0, 255] (uint8 or
float). The first operation is the ImageNet normalisation
``(x / 255 - mean) / std`` with mean (0.485, 0.456, 0.406) and std
(0.229, 0.224, 0.225), so callers never normalise themselves.

The encoder has exactly torchvision's ``resnet34`` structure (conv1 7x7/2 with
explicit (3, 3) padding, BN, ReLU, 3x3/2 max-pool with padding 1, layer1..layer4
of 3/4/6/3 BasicBlocks with 1x1 downsample + BN), so ImageNet weights map one to
one (``distillpose_jax.convert``). ``blocks`` (``ModelConfig.stage_blocks``) may
shorten the stages for tests, which check plumbing rather than what ResNet34
learns; ImageNet weights need the full 3/4/6/3. ``num_stages`` builds only the stages needed
and returns the global-average-pooled feature of each built stage:
L1..L4 = 64, 128, 256, 512-d.

Siamese: both images of a pair (or all four of a quadruplet) go through the same
encoder in one batch, so BatchNorm statistics in training mode are computed over
all of them.

``dtype`` (encoders and the two models): the computation dtype of the encoder.
``jnp.bfloat16`` is mixed precision: parameters and BatchNorm statistics stay
float32 (BatchNorm reduces in float32), convolutions run in bfloat16, and the pooled
descriptors and every head are float32 again, so the pose outputs and the losses
never see bfloat16 rounding. Inference always builds float32 models.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from distillpose_jax.auxiliary import get as get_aux
from distillpose_jax.config import RESNET34_BLOCKS
from distillpose_jax.geometry import quat_normalize

if TYPE_CHECKING:
    from distillpose_jax.config import Config

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STAGE_WIDTHS = (64, 128, 256, 512)
# torchvision BatchNorm: momentum 0.1 on the new value (= Flax momentum 0.9), eps 1e-5.
_BN = dict(momentum=0.9, epsilon=1e-5)


def normalize_images(x: jax.Array) -> jax.Array:
    x = x.astype(jnp.float32) / 255.0
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def max_pool_3x3_s2(x: jax.Array) -> jax.Array:
    """torchvision's MaxPool2d(3, 2, padding=1) on a non-negative input (it follows a ReLU): pad, then VALID.

    torchvision pads with -inf; on a ReLU output every window holds a real value >= 0, so padding with 0
    gives the same maximum. Explicit padding (rather than ``nn.max_pool(padding=...)``) keeps the graph
    exactly exportable to ONNX, and a finite pad value keeps it quantizable (an int8 calibration of a
    tensor holding -inf has an infinite range).
    """
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=0.0)
    return nn.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding="VALID")


class Conv(nn.Module):
    """Bias-free 2D convolution, NHWC/HWIO, explicit padding, like torchvision's ``Conv2d(bias=False)``.

    Parameter ``kernel`` (kh, kw, in, out), initialised like torchvision (He normal,
    fan-out). XLA:CPU lowers a stride-1 3x3 convolution on maps of 2x2 or smaller
    to a path far slower than the equivalent patch matmul (docs/benchmarks.md), which
    is what stage 4 sees at 64x64 inputs; on CPU those cases are computed as that
    matmul, which is the same arithmetic.
    """

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))

    def uses_patch_matmul(self, x) -> bool:
        h, w = x.shape[1:3]
        return (self.strides == (1, 1) and h * w <= 4 and tuple(self.kernel_size) != (1, 1)
                and jax.default_backend() == "cpu")

    @nn.compact
    def __call__(self, x):
        kh, kw = self.kernel_size
        init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
        kernel = self.param("kernel", init, (kh, kw, x.shape[-1], self.features))
        if self.uses_patch_matmul(x):
            return patch_matmul_conv(x, kernel, self.strides, self.padding)
        return jax.lax.conv_general_dilated(x, kernel.astype(x.dtype), self.strides, self.padding,
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))


def patch_matmul_conv(x, kernel, strides, padding):
    """The convolution as one matmul over (kh * kw * in) patches: the same arithmetic as the conv."""
    kh, kw, cin, cout = kernel.shape
    (pt, pb), (pl, pr) = padding
    sh, sw = strides
    xp = jnp.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    oh, ow = (xp.shape[1] - kh) // sh + 1, (xp.shape[2] - kw) // sw + 1
    cols = jnp.stack([xp[:, i : i + sh * (oh - 1) + 1 : sh, j : j + sw * (ow - 1) + 1 : sw]
                      for i in range(kh) for j in range(kw)], axis=3)
    return jnp.einsum("nhwkc,kco->nhwo", cols, kernel.reshape(kh * kw, cin, cout))


class BasicBlock(nn.Module):
    features: int
    strides: int = 1
    downsample: bool = False
    dtype: Any = jnp.float32

    def setup(self):
        s = (self.strides, self.strides)
        bn = dict(_BN, dtype=self.dtype)
        self.conv1 = Conv(self.features, (3, 3), s, padding=((1, 1), (1, 1)))
        self.bn1 = nn.BatchNorm(**bn)
        self.conv2 = Conv(self.features, (3, 3), padding=((1, 1), (1, 1)))
        self.bn2 = nn.BatchNorm(**bn)
        if self.downsample:
            self.downsample_conv = Conv(self.features, (1, 1), s)
            self.downsample_bn = nn.BatchNorm(**bn)

    def __call__(self, x, train: bool):
        y = nn.relu(self.bn1(self.conv1(x), use_running_average=not train))
        y = self.bn2(self.conv2(y), use_running_average=not train)
        if self.downsample:
            x = self.downsample_bn(self.downsample_conv(x), use_running_average=not train)
        return nn.relu(x + y)


class StageEncoder(nn.Module):
    """ResNet34 truncated after ``num_stages`` residual stages; returns [L1, ..., L_n]."""

    num_stages: int = 4
    dtype: Any = jnp.float32
    blocks: Sequence[int] = RESNET34_BLOCKS  # residual blocks per stage

    def setup(self):
        if not 1 <= self.num_stages <= 4:
            raise ValueError(f"num_stages must be in 1..4, got {self.num_stages}")
        self.conv1 = Conv(64, (7, 7), (2, 2), padding=((3, 3), (3, 3)))
        self.bn1 = nn.BatchNorm(**_BN, dtype=self.dtype)
        blocks = {}
        for stage in range(self.num_stages):
            width = STAGE_WIDTHS[stage]
            for b in range(self.blocks[stage]):
                first = b == 0 and stage > 0
                blocks[f"layer{stage + 1}_{b}"] = BasicBlock(width, 2 if first else 1, first, self.dtype,
                                                             name=f"layer{stage + 1}_{b}")
        self.layers = blocks

    def __call__(self, images, train: bool = False) -> list[jax.Array]:
        x = normalize_images(images).astype(self.dtype)
        x = nn.relu(self.bn1(self.conv1(x), use_running_average=not train))
        x = max_pool_3x3_s2(x)
        feats = []
        for stage in range(self.num_stages):
            for b in range(self.blocks[stage]):
                x = self.layers[f"layer{stage + 1}_{b}"](x, train)
            feats.append(jnp.mean(x.astype(jnp.float32), axis=(1, 2)))
        return feats


class MLPHead(nn.Module):
    """Dense(hidden) -> ReLU -> Dense(out) on the concatenation [f_a, f_b]."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, f_a, f_b):
        x = jnp.concatenate([f_a, f_b], axis=-1)
        return nn.Dense(self.out, name="out")(nn.relu(nn.Dense(self.hidden, name="hidden")(x)))


def split_pose(raw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Head output (..., 7) -> translation (..., 3) and unit quaternion (..., 4)."""
    return raw[..., :3], quat_normalize(raw[..., 3:])


class LayerwiseModel(nn.Module):
    """Stages 1-4 with a relative pose head P_i on every stage (the pretraining model)."""

    head_hidden: Sequence[int] = (128, 128, 128, 128)
    dtype: Any = jnp.float32
    stage_blocks: Sequence[int] = RESNET34_BLOCKS

    def setup(self):
        self.encoder = StageEncoder(4, self.dtype, tuple(self.stage_blocks))
        self.heads = [MLPHead(h, 7, name=f"P{i + 1}") for i, h in enumerate(self.head_hidden)]

    def embed(self, images, train: bool = False):
        return self.encoder(images, train)

    def poses(self, feats_db, feats_q):
        return [split_pose(head(a, b)) for head, a, b in zip(self.heads, feats_db, feats_q)]

    def embed_at(self, images, layer: int):
        """The descriptor L_layer (64, 128, 256 or 512-d), building only the stages it needs."""
        return self.encoder(images, False)[layer - 1]

    def pose_at(self, f_db, f_q, layer: int):
        return split_pose(self.heads[layer - 1](f_db, f_q))

    def __call__(self, img_db, img_q, train: bool = False):
        n = img_db.shape[0]
        feats = self.embed(jnp.concatenate([img_db, img_q], 0), train)
        f_db, f_q = [f[:n] for f in feats], [f[n:] for f in feats]
        return {"features_db": f_db, "features_q": f_q, "poses": self.poses(f_db, f_q)}


class DistilledModel(nn.Module):
    """Stage 1 + P1 (+ the head of an auxiliary loss that has one, 'PA' or 'PF'): fine-tuning and inference."""

    head_hidden: int = 128
    aux: str | None = None
    aux_hidden: int = 128
    dtype: Any = jnp.float32
    stage_blocks: Sequence[int] = RESNET34_BLOCKS

    def setup(self):
        outputs = get_aux(self.aux).head_outputs if self.aux is not None else 0
        if self.aux is not None and not outputs:
            raise ValueError(f"auxiliary loss {self.aux!r} has no head; build the model with aux=None")
        self.encoder = StageEncoder(1, self.dtype, tuple(self.stage_blocks))
        self.P1 = MLPHead(self.head_hidden, 7)
        if self.aux is not None:
            self.aux_head = MLPHead(self.aux_hidden, outputs, name=self.aux)

    def embed(self, images, train: bool = False):
        """The 64-d retrieval descriptor L1."""
        return self.encoder(images, train)[0]

    def pose(self, f_db, f_q):
        return split_pose(self.P1(f_db, f_q))

    def embed_at(self, images, layer: int = 1):
        if layer != 1:
            raise ValueError(f"the distilled model has only stage 1, asked for layer {layer}")
        return self.embed(images, False)

    def pose_at(self, f_db, f_q, layer: int = 1):
        if layer != 1:
            raise ValueError(f"the distilled model has only P1, asked for layer {layer}")
        return self.pose(f_db, f_q)

    def predict_aux(self, f_a, f_b):
        if self.aux is None:
            raise ValueError("this model has no auxiliary head")
        return self.aux_head(f_a, f_b)

    def __call__(self, img_db, img_q, train: bool = False):
        n = img_db.shape[0]
        f = self.embed(jnp.concatenate([img_db, img_q], 0), train)
        out = {"features_db": f[:n], "features_q": f[n:], "pose": self.pose(f[:n], f[n:])}
        if self.aux is not None:
            out["aux"] = self.predict_aux(f[:n], f[n:])
        return out


def init_variables(model: nn.Module, key: jax.Array, image_size: int) -> dict:
    """Fresh variables of a ``LayerwiseModel`` or ``DistilledModel``: both take a (database, query) pair of
    uint8 images, here one pair of zeros at the model's input size."""
    x = jnp.zeros((1, image_size, image_size, 3), jnp.uint8)
    return model.init(key, x, x)


def distill_variables(layerwise_variables: dict, distilled_init: dict) -> dict:
    """Distilled variables from layerwise ones: keep the stem, stage 1 (L1) and P1, drop the rest.

    ``distilled_init`` (from ``DistilledModel.init``) supplies the freshly
    initialised auxiliary head, if the distilled model has one.
    """
    out = {}
    for col, tree in distilled_init.items():
        src = layerwise_variables.get(col, {})
        new = dict(tree)
        if "encoder" in tree:
            enc = src["encoder"]
            missing = sorted(set(tree["encoder"]) - set(enc))
            if missing:
                raise KeyError(f"layerwise {col} lack encoder entries {missing}")
            new["encoder"] = {k: enc[k] for k in tree["encoder"]}
        if "P1" in tree:
            new["P1"] = src["P1"]
        out[col] = new
    return out


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


# ------------------------------------------------------------------ the models of a config

def layerwise_model(cfg: "Config", precision: str = "float32") -> LayerwiseModel:
    """The pretraining model; ``precision`` (an ``OptimConfig.precision``) is its encoder's compute dtype."""
    return _module(LayerwiseModel, head_hidden=(cfg.model.head_hidden,) * 4, dtype=jnp.dtype(precision),
                   stage_blocks=tuple(cfg.model.stage_blocks))


def distilled_model(cfg: "Config", precision: str = "float32") -> DistilledModel:
    """Stage 1 + P1, plus the auxiliary head when ``cfg.aux.name`` is a loss with one (PA, PF)."""
    head = cfg.aux.name if cfg.aux.name and get_aux(cfg.aux.name).head_outputs else None
    return _module(DistilledModel, head_hidden=cfg.model.head_hidden, aux=head, aux_hidden=cfg.model.aux_hidden,
                   dtype=jnp.dtype(precision), stage_blocks=tuple(cfg.model.stage_blocks))


@functools.lru_cache(maxsize=64)
def _module(cls, **settings):
    """One (immutable) module per class and settings: a ``TrainState`` holds ``model.apply``, and bound methods
    compare by their module's identity, so equal settings must give the same module for two runs of one
    configuration to share their jitted steps (``train.trainer``)."""
    return cls(**settings)
