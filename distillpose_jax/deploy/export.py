"""``bin/export``: the distilled encoder and P1 as ONNX, verified with ONNX Runtime.

Writes into ``--out``:

* ``encoder.onnx``: float32 NHWC images (B, S, S, 3) with values in [0, 255] -> (B, 64) descriptors
  (the ImageNet normalisation is inside the graph);
* ``head.onnx``: (f_db (B, 64), f_q (B, 64)) -> (t_rel (B, 3), q_rel (B, 4), unit);
* ``model.json``: image size, relative-pose frame, model fingerprint, and the measured max |ONNX - JAX|;
* with ``--int8``: ``encoder.int8.onnx``, the encoder statically quantized by ONNX Runtime (QDQ, int8
  per-channel weights, uint8 activations) with ranges calibrated on the scene's own database images, and
  its measured descriptor error against float32 in ``model.json``.

On a device with only onnxruntime and numpy, ``distillpose_jax/deploy/onnx_localize.py`` (stdlib + numpy +
onnxruntime, copy it next to the models) localizes a query against a database ``.npz`` from
``bin/build-db``.

The encoder's max-pool is written as explicit (zero) padding + a VALID pool because exporters have been seen to drop
``nn.max_pool``'s padding silently; the round trip here compares outputs, since a silent mismatch is exactly
the failure to catch.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.infra.errors import LocalizeError
from distillpose_jax.deploy.onnx import (
    clean_onnx,
    onnx_file_encoder,
    onnx_fingerprint,
)

TOLERANCE = 1e-4


def export(model, out_dir: str | Path, check_images: np.ndarray | None = None) -> dict:
    import jax.numpy as jnp
    from jax2onnx import to_onnx

    if model.kind != "distilled":
        raise LocalizeError(f"{model.workdir}: export takes a distilled or fine-tuned workdir (stage 1 + P1), "
                            f"this is a {model.kind} one ({model.name})")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LocalizeError(f"{out}: exists and is not a folder; --out names the folder to write the ONNX files into")
    out.mkdir(parents=True, exist_ok=True)
    s = model.image_size
    m, v = model.model, model.variables
    enc = lambda images: m.apply(v, images, 1, method=type(m).embed_at)  # noqa: E731
    head = lambda f_db, f_q: m.apply(v, f_db, f_q, 1, method=type(m).pose_at)  # noqa: E731
    stale = out / "encoder.int8.onnx"  # made from an earlier encoder.onnx: it must not outlive it
    if stale.is_file():
        stale.unlink()
        print(f"note: removed {stale} of the previous export (bin/export --int8 makes it again)", file=sys.stderr)
    # Exported beside their final names, then cleaned, stamped and renamed: a failed export leaves no half file.
    for fn, shapes, name, ins, outs in ((enc, [("B", s, s, 3)], "encoder.onnx", ["images"], ["descriptor"]),
                                        (head, [("B", 64), ("B", 64)], "head.onnx", ["f_db", "f_q"], ["t_rel", "q_rel"])):
        with atomic.atomic_path(out / name, ".onnx") as tmp:
            to_onnx(fn, shapes, return_mode="file", output_path=str(tmp), input_names=ins, output_names=outs)
            clean_onnx(tmp, model.fingerprint)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (4, s, s, 3)).astype(np.float32)
    if check_images is not None:
        imgs = np.concatenate([imgs, np.asarray(check_images, np.float32)])
    errs = verify(out, imgs, lambda x: np.asarray(enc(jnp.asarray(x))), lambda a, b: [np.asarray(t) for t in head(a, b)])
    meta = {"image_size": s, "frame": model.frame, "fingerprint": model.fingerprint, "name": model.name,
            "max_abs_diff": errs, "checked_images": int(len(imgs)), "input": "float32 NHWC RGB in [0, 255]"}
    atomic.write_json(out / "model.json", meta, indent=1)
    return meta


def evenly_spaced(n: int, k: int) -> np.ndarray:
    """``min(k, n)`` indices spread evenly over ``range(n)``: which database frames calibrate the int8 encoder."""
    return np.linspace(0, n - 1, min(k, n)).round().astype(int)


def quantize_encoder(out_dir: str | Path, calibration: np.ndarray, batch_size: int = 16) -> dict:
    """``encoder.int8.onnx`` from ``encoder.onnx``: ONNX Runtime's pre-processing (shape inference, graph
    optimisation), then static QDQ quantization calibrated (min-max) on ``calibration`` (N, S, S, 3) images.

    Returns the descriptor error on the calibration images, max and median over images of
    ``|f_int8 - f_fp32| / |f_fp32|``, also written into ``model.json``.
    """
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out = Path(out_dir)
    x = np.asarray(calibration, np.float32)
    if x.ndim != 4 or not len(x):
        raise LocalizeError(f"int8 calibration needs a stack of images (N, S, S, 3), got shape {x.shape}")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.batches = iter([{"images": x[i : i + batch_size]} for i in range(0, len(x), batch_size)])

        def get_next(self):
            return next(self.batches, None)

    pre = out / "encoder.pre.onnx"
    quant_pre_process(str(out / "encoder.onnx"), str(pre))
    try:
        with atomic.atomic_path(out / "encoder.int8.onnx", ".onnx") as tmp:
            quantize_static(str(pre), str(tmp), Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8)
            clean_onnx(tmp, onnx_fingerprint(out / "encoder.onnx"))  # the float encoder's model
    finally:
        pre.unlink(missing_ok=True)
    a = onnx_file_encoder(out / "encoder.onnx")(x)
    b = onnx_file_encoder(out / "encoder.int8.onnx")(x)
    if not np.isfinite(b).all():
        raise RuntimeError("the int8 encoder returns non-finite descriptors; calibrate on real images of the scene")
    rel = np.linalg.norm(b - a, axis=1) / np.maximum(np.linalg.norm(a, axis=1), 1e-12)
    info = {"calibration_images": int(len(x)), "descriptor_rel_err_max": float(rel.max()),
            "descriptor_rel_err_median": float(np.median(rel)), "format": "QDQ, int8 per-channel weights, uint8 activations"}
    meta_path = out / "model.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        meta["int8"] = info
        atomic.write_json(meta_path, meta, indent=1)
    return info


def verify(out: Path, imgs: np.ndarray, enc_ref, head_ref) -> dict:
    """Max |ONNX Runtime - JAX| of both graphs; raises when above the tolerance."""
    import onnxruntime as ort

    enc = ort.InferenceSession(str(out / "encoder.onnx"), providers=["CPUExecutionProvider"])
    head = ort.InferenceSession(str(out / "head.onnx"), providers=["CPUExecutionProvider"])
    f_onnx = enc.run(None, {"images": imgs})[0]
    f_ref = enc_ref(imgs)
    f_db, f_q = f_ref[::-1].copy(), f_ref.copy()
    t_onnx, q_onnx = head.run(None, {"f_db": f_db, "f_q": f_q})
    t_ref, q_ref = head_ref(f_db, f_q)
    errs = {"encoder": float(np.abs(f_onnx - f_ref).max()), "head_t": float(np.abs(t_onnx - t_ref).max()),
            "head_q": float(np.abs(q_onnx - q_ref).max())}
    bad = {k: e for k, e in errs.items() if not e <= TOLERANCE}
    if bad:
        raise RuntimeError(f"ONNX export does not match JAX within {TOLERANCE}: {bad}")
    return errs
