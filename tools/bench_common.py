"""What every benchmark section shares: timing, the machine's measured peaks, random models and databases."""

from __future__ import annotations

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax.inference import Database
from distillpose_jax.inference.onnx import ort_session
from distillpose_jax.models import DistilledModel, LayerwiseModel, count_params


# FLOPs (multiply + add) of the L1 encoder at 224x224: conv1 112^2*64*7*7*3*2 + 6 convs 56^2*64*64*9*2 (+ 1x1-free stage 1).
L1_GFLOP_224 = (112 * 112 * 64 * 7 * 7 * 3 * 2 + 6 * 56 * 56 * 64 * 64 * 9 * 2) / 1e9


def median_time(fn, repeats: int = 10, warmup: int = 2) -> float:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')} x{jax.device_count()} ({platform.processor() or platform.machine()})"


def jax_matmul_gflops(n: int = 4096, dtype=jnp.float32) -> float:
    """jax.jit's square GEMM rate (what the XLA flag study compares each flag set with)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32).astype(dtype)
    f = jax.jit(lambda a: a @ a)
    return 2 * n**3 / median_time(lambda: f(a), repeats=5) / 1e9


def ort_matmul(n: int, a_type: int, b_type: int, op: str = "MatMul"):
    import onnx
    from onnx import TensorProto, helper

    out_type = TensorProto.INT32 if op == "MatMulInteger" else a_type
    g = helper.make_graph([helper.make_node(op, ["A", "B"], ["C"])], "gemm",
                          [helper.make_tensor_value_info("A", a_type, [n, n]), helper.make_tensor_value_info("B", b_type, [n, n])],
                          [helper.make_tensor_value_info("C", out_type, [n, n])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = min(m.ir_version, 9)
    onnx.checker.check_model(m)
    return ort_session(m.SerializeToString())


def gemm_peaks(n: int = 4096) -> dict:
    """Square GEMM rates in the same process: float32 from numpy (its BLAS), jax.jit and ONNX Runtime; the peak
    every fraction in this report is taken against is the best of the three. bfloat16 (jax, torch when
    installed) and int8 (ONNX Runtime MatMulInteger, uint8 x int8 -> int32) show what the low-precision units
    reach here. GFLOP/s (GOP/s for int8) = 2 n^3 / time."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    rate = lambda t: 2 * n**3 / t / 1e9  # noqa: E731
    out = {"n": n, "float32": {}, "bfloat16": {}, "int8": {}}
    out["float32"]["numpy"] = rate(median_time(lambda: a @ a, repeats=5))
    out["float32"]["jax"] = jax_matmul_gflops(n)
    out["bfloat16"]["jax"] = jax_matmul_gflops(n, jnp.bfloat16)
    try:
        from onnx import TensorProto

        sess = ort_matmul(n, TensorProto.FLOAT, TensorProto.FLOAT)
        out["float32"]["onnxruntime"] = rate(median_time(lambda: sess.run(None, {"A": a, "B": a})[0], repeats=5))
        s8 = ort_matmul(n, TensorProto.UINT8, TensorProto.INT8, "MatMulInteger")
        au, bs = rng.integers(0, 256, (n, n), dtype=np.uint8), rng.integers(-128, 128, (n, n), dtype=np.int8)
        out["int8"]["onnxruntime"] = rate(median_time(lambda: s8.run(None, {"A": au, "B": bs})[0], repeats=5))
    except ImportError as e:
        out["float32"]["onnxruntime"] = f"skipped: {e}"
    try:
        import torch

        tb = torch.from_numpy(a).to(torch.bfloat16)
        out["bfloat16"]["torch"] = rate(median_time(lambda: tb @ tb, repeats=5))
    except ImportError:
        out["bfloat16"]["torch"] = "skipped: torch not installed"
    best = max((v, k) for k, v in out["float32"].items() if isinstance(v, float))
    out["peak_gflops"], out["peak_from"] = best
    return out


def param_counts() -> dict:
    x = jnp.zeros((1, 64, 64, 3), jnp.uint8)
    d = jax.eval_shape(lambda: DistilledModel().init(jax.random.key(0), x, x))["params"]
    l = jax.eval_shape(lambda: LayerwiseModel().init(jax.random.key(0), x, x))["params"]
    return {"distilled_encoder": count_params(d["encoder"]), "P1": count_params(d["P1"]),
            "distilled_total": count_params(d), "layerwise_total": count_params(l),
            "layerwise_encoder": count_params(l["encoder"]), "descriptor_dims": {"distillpose": 64, "nnnet": 512}}


def random_db(model, n: int):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Database(rng.normal(size=(n, model.descriptor_dim)).astype(np.float32), rng.normal(size=(n, 3)), q,
                    [str(i) for i in range(n)], "bench", model.fingerprint, model.layer, model)


def peak_memory_gb() -> float | str:
    stats = jax.devices()[0].memory_stats() or {}
    return stats["peak_bytes_in_use"] / 2**30 if "peak_bytes_in_use" in stats else "not reported by this backend"
