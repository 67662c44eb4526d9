"""ImageNet weight import, proven on a randomly initialised PyTorch ResNet34 with torchvision's names."""

import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax.convert import WeightImportError, convert_resnet34, load_imagenet_encoder, read_state_dict
from distillpose_jax.models import StageEncoder

torch = pytest.importorskip("torch", reason="torch is an optional extra (CI installs torch==2.13.0)")
nn = torch.nn
from tools.torch_reference import TorchResNet34  # noqa: E402


@pytest.fixture(scope="module")
def torch_model():
    torch.manual_seed(0)
    m = TorchResNet34()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.BatchNorm2d):  # non-trivial statistics and affine terms
                mod.weight.copy_(torch.rand(mod.weight.shape, generator=g) + 0.5)
                mod.bias.copy_(torch.randn(mod.bias.shape, generator=g) * 0.1)
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=g) * 0.1)
                mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=g) + 0.5)
    return m.eval()


def _mean_std():
    return np.array([0.485, 0.456, 0.406])[None, :, None, None], np.array([0.229, 0.224, 0.225])[None, :, None, None]


@pytest.mark.parametrize("fmt", ["pth", "npz", "safetensors"])
def test_flax_features_equal_torch(torch_model, tmp_path, fmt):
    sd = torch_model.state_dict()
    path = tmp_path / f"resnet34.{fmt}"
    if fmt == "pth":
        torch.save(sd, path)
    elif fmt == "npz":
        np.savez(path, **{k: v.numpy() for k, v in sd.items()})
    else:
        _write_safetensors(path, {k: v.numpy() for k, v in sd.items() if v.dtype == torch.float32})
    variables = load_imagenet_encoder(path, num_stages=4)
    # 64x64 inputs give 2x2 maps in stage 4, which the encoder computes as a patch matmul: covered here too.
    imgs = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3)).astype(np.uint8)
    feats = StageEncoder(4).apply(variables, jnp.asarray(imgs))
    mean, std = _mean_std()
    x = torch.tensor(((imgs.transpose(0, 3, 1, 2) / 255.0 - mean) / std).astype(np.float32))
    with torch.no_grad():
        ref = torch_model(x)
    for f, r in zip(feats, ref):
        np.testing.assert_allclose(np.asarray(f), r.numpy(), atol=1e-4, rtol=1e-4)


def _write_safetensors(path, tensors):
    import json
    import struct

    header, blobs, offset = {}, [], 0
    for k, v in tensors.items():
        b = np.ascontiguousarray(v).tobytes()
        header[k] = {"dtype": "F32", "shape": list(v.shape), "data_offsets": [offset, offset + len(b)]}
        blobs.append(b)
        offset += len(b)
    h = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(h)) + h + b"".join(blobs))


def test_one_stage_import_ignores_later_stages(torch_model):
    sd = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    v1 = convert_resnet34(sd, num_stages=1)
    assert "layer2_0" not in v1["params"]
    x = jnp.asarray(np.random.default_rng(1).integers(0, 256, (1, 64, 64, 3)).astype(np.uint8))
    v4 = convert_resnet34(sd, num_stages=4)
    np.testing.assert_allclose(StageEncoder(1).apply(v1, x)[0], StageEncoder(4).apply(v4, x)[0], rtol=1e-6)


def test_bad_state_dicts_are_listed(torch_model, tmp_path):
    sd = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    broken = dict(sd)
    del broken["layer1.0.conv1.weight"]
    broken["layer3.1.bn2.running_var"] = np.ones(7, np.float32)
    broken["head.weight"] = np.ones(3, np.float32)
    with pytest.raises(WeightImportError) as err:
        convert_resnet34(broken, source="bad.npz")
    msg = str(err.value)
    assert "bad.npz" in msg
    assert "missing keys (1): layer1.0.conv1.weight" in msg
    assert "layer3.1.bn2.running_var: file (7,) vs model (256,)" in msg
    assert "unknown keys (1): head.weight" in msg
    with pytest.raises(WeightImportError, match="unknown weight file type"):
        read_state_dict(tmp_path.joinpath("w.txt").write_text("x") and tmp_path / "w.txt")
