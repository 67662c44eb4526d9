"""Import torchvision ``resnet34`` ImageNet weights into the Flax stage encoder.

Accepted files: a PyTorch ``.pth``/``.pt`` state dict (needs torch; a checkpoint
dict holding ``state_dict`` works too), or the same keys in ``.npz`` or
``.safetensors`` (read here with numpy, no extra dependency).

Mapping (torchvision key -> Flax variable under ``encoder``):
``conv1.weight`` (OIHW) -> ``params/conv1/kernel`` (HWIO);
``bn1.{weight,bias}`` -> ``params/bn1/{scale,bias}``;
``bn1.{running_mean,running_var}`` -> ``batch_stats/bn1/{mean,var}``;
``layerS.B.{conv1,bn1,conv2,bn2}`` -> ``layerS_B/...``;
``layerS.B.downsample.{0,1}`` -> ``layerS_B/downsample_{conv,bn}``.
``fc.*`` and ``*.num_batches_tracked`` are ignored, and so are the stages the
encoder does not build. Anything else unknown, missing or mis-shaped is an error
listing the keys.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax.infra.errors import UserError
from distillpose_jax.models import StageEncoder

_BN_PARAM = {"scale": "weight", "bias": "bias"}
_BN_STAT = {"mean": "running_mean", "var": "running_var"}
_SAFETENSORS_DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64, "I32": np.int32,
                       "BF16": None}


class WeightImportError(UserError):
    """The weight file does not fit the ResNet34 encoder; the message lists the keys."""


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    raw = Path(path).read_bytes()
    try:
        (n,) = struct.unpack("<Q", raw[:8])
        header = json.loads(raw[8 : 8 + n])
    except (struct.error, ValueError) as e:
        raise WeightImportError(f"{path}: not a safetensors file ({e})") from None
    out = {}
    base = 8 + n
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = _SAFETENSORS_DTYPES.get(info["dtype"])
        start, end = info["data_offsets"]
        buf = raw[base + start : base + end]
        if info["dtype"] == "BF16":
            arr = (np.frombuffer(buf, np.uint16).astype(np.uint32) << 16).view(np.float32)
        elif dtype is None:
            raise WeightImportError(f"{path}: tensor {name} has unsupported dtype {info['dtype']}")
        else:
            arr = np.frombuffer(buf, dtype)
        out[name] = arr.reshape(info["shape"]).copy()
    return out


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a torchvision-style state dict from .pth/.pt, .npz or .safetensors."""
    path = Path(path)
    if not path.is_file():
        raise WeightImportError(f"{path}: weight file not found")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    if suffix == ".safetensors":
        return read_safetensors(path)
    if suffix in (".pth", ".pt", ".bin"):
        try:
            import torch
        except ImportError:
            raise WeightImportError(
                f"{path}: reading a PyTorch file needs torch (pip install torch), or convert it to .npz/.safetensors"
            ) from None
        sd = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        return {k.removeprefix("module."): v.detach().cpu().numpy() for k, v in sd.items()}
    raise WeightImportError(f"{path}: unknown weight file type {suffix!r} (use .pth, .npz or .safetensors)")


def _torch_prefix(flax_module: str) -> str:
    if flax_module in ("conv1", "bn1"):
        return flax_module
    block, _, sub = flax_module.partition("/")
    stage, b = block.removeprefix("layer").split("_")
    sub = {"downsample_conv": "downsample.0", "downsample_bn": "downsample.1"}.get(sub, sub)
    return f"layer{stage}.{b}.{sub}"


def _encoder_template(num_stages: int):
    x = jnp.zeros((1, 32, 32, 3), jnp.float32)
    return jax.eval_shape(lambda: StageEncoder(num_stages).init(jax.random.key(0), x))


def _flatten(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _set(tree, path, value):
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def convert_resnet34(state_dict: dict[str, np.ndarray], num_stages: int = 4, source: str = "state dict") -> dict:
    """torchvision resnet34 state dict -> ``{'params': {...}, 'batch_stats': {...}}`` of a StageEncoder."""
    template = _encoder_template(num_stages)
    out: dict = {}
    expected, missing, misshaped = set(), [], []
    for col, tree in template.items():
        for path, leaf in _flatten(tree):
            module, name = "/".join(path[:-1]), path[-1]
            prefix = _torch_prefix(module)
            if name == "kernel":
                key = f"{prefix}.weight"
            else:
                key = f"{prefix}.{(_BN_PARAM if col == 'params' else _BN_STAT)[name]}"
            expected.add(key)
            if key not in state_dict:
                missing.append(key)
                continue
            arr = np.asarray(state_dict[key], np.float32)
            if name == "kernel":
                arr = arr.transpose(2, 3, 1, 0) if arr.ndim == 4 else arr  # OIHW -> HWIO
            if arr.shape != tuple(leaf.shape):
                misshaped.append(f"{key}: file {tuple(state_dict[key].shape)} vs model {tuple(leaf.shape)} (after OIHW->HWIO)")
                continue
            _set(out, (col,) + path, jnp.asarray(arr))
    skipped_stages = tuple(f"layer{s}." for s in range(num_stages + 1, 5))
    unknown = sorted(
        k for k in state_dict
        if k not in expected and not k.startswith("fc.") and not k.endswith("num_batches_tracked")
        and not k.startswith(skipped_stages)
    )
    problems = []
    if missing:
        problems.append(f"missing keys ({len(missing)}): {', '.join(missing)}")
    if misshaped:
        problems.append(f"mis-shaped keys ({len(misshaped)}): {'; '.join(misshaped)}")
    if unknown:
        problems.append(f"unknown keys ({len(unknown)}): {', '.join(unknown)}")
    if problems:
        raise WeightImportError(f"{source}: does not fit a torchvision resnet34 with {num_stages} stage(s): " + " | ".join(problems))
    return out


def load_imagenet_encoder(path: str | os.PathLike, num_stages: int = 4) -> dict:
    return convert_resnet34(read_state_dict(path), num_stages, source=str(path))


def replace_encoder(variables: dict, encoder_vars: dict) -> dict:
    """Model variables with their ``encoder`` subtrees replaced by imported ones."""
    out = {col: dict(tree) for col, tree in variables.items()}
    for col, tree in encoder_vars.items():
        out[col]["encoder"] = tree
    return out
