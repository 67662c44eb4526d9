"""What every benchmark section shares: timing, the machine's measured peaks, random models and databases."""

from __future__ import annotations

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax.inference import Database
from distillpose_jax.deploy.onnx import ort_session
from distillpose_jax.models import DistilledModel, LayerwiseModel, count_params


# FLOPs (multiply + add) of the L1 encoder at 224x224: conv1 112^2*64*7*7*3*2 + 6 convs 56^2*64*64*9*2 (+ 1x1-free stage 1).
L1_GFLOP_224 = (112 * 112 * 64 * 7 * 7 * 3 * 2 + 6 * 56 * 56 * 64 * 64 * 9 * 2) / 1e9


def times_of(fn, repeats: int = 10, warmup: int = 2) -> np.ndarray:
    """Seconds of each of ``repeats`` calls of ``fn`` (its result made ready) after ``warmup`` untimed ones."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return np.asarray(times)


def median_time(fn, repeats: int = 10, warmup: int = 2) -> float:
    return float(np.median(times_of(fn, repeats, warmup)))


# The vector extensions a figure here depends on (lscpu / /proc/cpuinfo names): fp32 GEMM (avx2, fma, avx512f),
# bfloat16 (avx512_bf16, amx_bf16) and int8 (avx_vnni, avx512_vnni, amx_int8) units.
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")
BF16_UNITS = ("avx512_bf16", "amx_bf16")
INT8_UNITS = ("avx2", "avx512_vnni", "avx_vnni", "amx_int8")  # AVX2 has 8-bit multiply-adds (vpmaddubsw), no VNNI
PROBE_N = 512  # low-precision products are first timed at this size
PROBE_BUDGET_S = 5.0  # and run at full size only where that is predicted to take at most this long


def cpu_info() -> dict:
    """The CPU every figure of a report was measured on: model name, core count and which of ``CPU_FLAGS`` it has
    (read from /proc/cpuinfo; elsewhere the platform's processor string and no flags)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and model in ("", platform.machine(), platform.processor()):
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
    except OSError:
        pass
    import os

    have = [f for f in CPU_FLAGS if f in flags]
    return {"model": model, "cores": os.cpu_count(), "flags": have,
            "summary": f"{model}, {os.cpu_count()} cores, " + (" ".join(have) if have else "no AVX2") +
                       ("" if any(f in flags for f in BF16_UNITS) else "; no bfloat16 units") +
                       ("" if any(f in flags for f in INT8_UNITS) else "; no int8 dot-product units")}


def sized_probe(run_at, n: int, units: tuple[str, ...], cpu: dict) -> float | str:
    """GFLOP/s of ``run_at(m)`` (returns a thunk of one m x m product) at ``n``, first timed at ``PROBE_N``: where the
    CPU lacks ``units`` or the full size would take more than ``PROBE_BUDGET_S`` (7 products), the small figure
    stands with the reason, e.g. torch's bfloat16 product on an AVX2-only CPU (about 1 GFLOP/s: 22 minutes)."""
    rate = lambda m, t: 2 * m**3 / t / 1e9  # noqa: E731
    small = rate(PROBE_N, median_time(run_at(PROBE_N), repeats=3, warmup=1))
    predicted = 7 * 2 * n**3 / (small * 1e9)
    if not any(u in cpu["flags"] for u in units):
        return f"skipped at {n}: this CPU has none of {', '.join(units)}; {small:.1f} GFLOP/s at {PROBE_N}"
    if predicted > PROBE_BUDGET_S:
        return f"skipped at {n}: {small:.1f} GFLOP/s at {PROBE_N} predicts {predicted:.0f} s"
    return rate(n, median_time(run_at(n), repeats=5))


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


def gemm_peaks(n: int = 4096, cpu: dict | None = None) -> dict:
    """Square GEMM rates in the same process: float32 from numpy (its BLAS), jax.jit and ONNX Runtime; the peak
    every fraction in this report is taken against is the best of the three. bfloat16 (jax, torch when
    installed) and int8 (ONNX Runtime MatMulInteger, uint8 x int8 -> int32) show what the low-precision units
    reach here, each sized first (``sized_probe``): on a CPU without those units, or where the full product would
    take long, the small product's rate stands with the reason. GFLOP/s (GOP/s for int8) = 2 n^3 / time."""
    cpu = cpu or cpu_info()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    rate = lambda t: 2 * n**3 / t / 1e9  # noqa: E731
    out = {"n": n, "cpu": cpu["summary"], "float32": {}, "bfloat16": {}, "int8": {}}
    out["float32"]["numpy"] = rate(median_time(lambda: a @ a, repeats=5))
    out["float32"]["jax"] = jax_matmul_gflops(n)

    def jax_bf16(m):
        x = jax.random.normal(jax.random.key(0), (m, m), jnp.float32).astype(jnp.bfloat16)
        f = jax.jit(lambda x: x @ x)
        return lambda: f(x)

    out["bfloat16"]["jax"] = sized_probe(jax_bf16, n, BF16_UNITS, cpu)
    try:
        from onnx import TensorProto

        sess = ort_matmul(n, TensorProto.FLOAT, TensorProto.FLOAT)
        out["float32"]["onnxruntime"] = rate(median_time(lambda: sess.run(None, {"A": a, "B": a})[0], repeats=5))

        def ort_int8(m):
            s8 = ort_matmul(m, TensorProto.UINT8, TensorProto.INT8, "MatMulInteger")
            au, bs = rng.integers(0, 256, (m, m), dtype=np.uint8), rng.integers(-128, 128, (m, m), dtype=np.int8)
            return lambda: s8.run(None, {"A": au, "B": bs})[0]

        out["int8"]["onnxruntime"] = sized_probe(ort_int8, n, INT8_UNITS, cpu)
    except ImportError as e:
        out["float32"]["onnxruntime"] = f"skipped: {e}"
    try:
        import torch

        def torch_bf16(m):
            tb = torch.from_numpy(a[:m, :m].copy()).to(torch.bfloat16)
            return lambda: tb @ tb

        out["bfloat16"]["torch"] = sized_probe(torch_bf16, n, BF16_UNITS, cpu)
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
