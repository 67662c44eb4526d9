"""``bin/benchmark``: the paper's lightness claims, measured on this machine, side by side in one process.

All timings are medians over repeated runs after a warm-up (compilation excluded).
Weights are random: the timings do not depend on them.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax import atomic, parallel
from distillpose_jax.cli.common import command
from distillpose_jax.config import OptimConfig, load_config
from distillpose_jax.data.mining import bilateral_overlaps
from distillpose_jax.data.pipeline import EpochSampler, PairSource
from distillpose_jax.data.sevenscenes import SEVEN_SCENES_INTRINSICS
from distillpose_jax.inference import Database, localize
from distillpose_jax.inference.model import embed_map_fn, random_model
from distillpose_jax.inference.onnx import ort_session, session_encoder
from distillpose_jax.inference.search import (
    nearest_neighbours_chunked,
    squared_distances,
)
from distillpose_jax.models import DistilledModel, LayerwiseModel, count_params
from distillpose_jax.train import steps as S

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


def _ort_matmul(n: int, a_type: int, b_type: int, op: str = "MatMul"):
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

        sess = _ort_matmul(n, TensorProto.FLOAT, TensorProto.FLOAT)
        out["float32"]["onnxruntime"] = rate(median_time(lambda: sess.run(None, {"A": a, "B": a})[0], repeats=5))
        s8 = _ort_matmul(n, TensorProto.UINT8, TensorProto.INT8, "MatMulInteger")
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


def localize_latency(size: int = 224, n_db: int = 10_000) -> dict:
    """Per-query latency of both methods with both encoder backends; ratios like for like (same backend)."""
    img = np.random.default_rng(0).integers(0, 256, (size, size, 3)).astype(np.uint8)
    out = {}
    for name, kind, method in (("distillpose", "distilled", "distillpose"), ("nnnet", "layerwise", "nnnet")):
        m = random_model(kind, size)
        db = random_db(m, n_db)
        out[name + "_ms"] = 1000 * median_time(lambda: localize(img, db, method=method).t, repeats=10)
        try:
            localize(img, db, method=method, backend="onnx")
            out[name + "_onnx_encoder_ms"] = 1000 * median_time(
                lambda: localize(img, db, method=method, backend="onnx").t, repeats=10)
        except ImportError as e:
            out[name + "_onnx_encoder_ms"] = f"skipped: {e}"
    # What localize adds to its encoder (search, head, composition, transfers, dispatch), same backend.
    m = random_model("distilled", size)
    db = random_db(m, n_db)
    stack = np.random.default_rng(1).integers(0, 256, (8, size, size, 3)).astype(np.uint8)
    for label, x in (("batch1", img[None]), ("stack8", stack)):
        xj = jnp.asarray(x)
        enc = median_time(lambda xj=xj: m.embed(xj), repeats=10)
        out[f"distillpose_jax_{label}_localize_over_encoder"] = median_time(lambda x=x: localize(x, db).t, repeats=10) / enc
        try:
            sess, xf = m.onnx_encoder(), x.astype(np.float32)
            enc = median_time(lambda sess=sess, xf=xf: sess.run(None, {"images": xf})[0], repeats=10)
            out[f"distillpose_onnx_{label}_localize_over_encoder"] = median_time(
                lambda x=x: localize(x, db, backend="onnx").t, repeats=10) / enc
        except ImportError:
            pass
    out["speedup"] = out["nnnet_ms"] / out["distillpose_ms"]
    if isinstance(out.get("distillpose_onnx_encoder_ms"), float):
        out["speedup_onnx_encoder"] = out["nnnet_onnx_encoder_ms"] / out["distillpose_onnx_encoder_ms"]
        out["speedup_best_vs_best"] = (min(out["nnnet_ms"], out["nnnet_onnx_encoder_ms"])
                                       / min(out["distillpose_ms"], out["distillpose_onnx_encoder_ms"]))
    return out


def encoder_throughput(size: int = 224, peak: float | None = None) -> dict:
    m = random_model("distilled", size)
    x1 = jnp.asarray(np.random.default_rng(0).integers(0, 256, (1, size, size, 3)), jnp.uint8)
    t1 = median_time(lambda: m.embed(x1), repeats=10)
    gflops = L1_GFLOP_224 * (size / 224) ** 2 / t1
    res = {"encoder_ms_batch1": 1000 * t1, "encoder_gflops": gflops}
    if peak:
        res["fraction_of_peak"] = gflops / peak
    try:
        sess = m.onnx_encoder()
        xf = np.asarray(x1, np.float32)
        t_ort = median_time(lambda: sess.run(None, {"images": xf})[0], repeats=10)
        res["encoder_onnxruntime_ms_batch1"] = 1000 * t_ort
        res["encoder_onnxruntime_gflops"] = L1_GFLOP_224 * (size / 224) ** 2 / t_ort
        if peak:
            res["onnxruntime_fraction_of_peak"] = res["encoder_onnxruntime_gflops"] / peak
    except ImportError as e:
        res["encoder_onnxruntime_ms_batch1"] = f"skipped: {e}"
    res.update(db_build_throughput(peak=peak))
    return res


def db_build_throughput(bs: int = 32, peak: float | None = None) -> dict:
    """Images/s encoding a batch at once or image by image under ``lax.map``: what ``embed_many`` chooses from."""
    res = {}
    for kind in ("distilled", "layerwise"):
        for size in (32, 224):
            m = random_model(kind, size)
            xb = jnp.asarray(np.random.default_rng(0).integers(0, 256, (bs, size, size, 3)), jnp.uint8)
            mapped = embed_map_fn(m.model, m.layer)
            key = f"db_build_images_per_s {kind} L{m.layer} {size}x{size} batch{bs}"
            res[key + " batched"] = bs / median_time(lambda: m.embed(xb), repeats=3)
            res[key + " mapped"] = bs / median_time(lambda: mapped(m.variables, xb), repeats=3)
            res[key + " embed_many uses"] = "mapped" if m.maps_single_images else "batched"
            if kind == "distilled":  # build_database(..., encoder="onnx"), bin/build-db --encoder onnx
                try:
                    sess, xf = m.onnx_encoder(), np.asarray(xb, np.float32)
                    t = median_time(lambda sess=sess, xf=xf: sess.run(None, {"images": xf})[0], repeats=3)
                    res[key + " onnxruntime batched"] = bs / t
                    if peak:
                        res[key + " onnxruntime batched fraction_of_peak"] = bs * L1_GFLOP_224 * (size / 224) ** 2 / t / peak
                except ImportError:
                    pass
    return res


def nn_search() -> dict:

    out = {}
    rng = np.random.default_rng(0)
    for n in (1_000, 10_000, 100_000, 1_000_000):
        desc = jnp.asarray(rng.normal(size=(n, 64)), jnp.float32)
        sq = jnp.sum(desc * desc, -1)
        for nq in (1, 1000):
            q = jnp.asarray(rng.normal(size=(nq, 64)), jnp.float32)
            out[f"N={n:.0e} queries={nq} ms"] = 1000 * median_time(lambda: nearest_neighbours_chunked(q, desc, sq)[0],
                                                                    repeats=3, warmup=1)
    out["selection, N=1e6, one query, ms"] = _selection_methods(desc, sq, jnp.asarray(rng.normal(size=(1, 64)), jnp.float32))
    return out


def _selection_methods(desc, sq, q) -> dict:
    """Exact 1-NN selections over one distance row: which reduction is fastest (all must agree)."""
    d2 = squared_distances

    def two_level(q, d, s, width=1000):
        x = d2(q, d, s)
        pad = (-x.shape[1]) % width
        x = jnp.pad(x, ((0, 0), (0, pad)), constant_values=jnp.inf).reshape(x.shape[0], -1, width)
        blk = jnp.argmin(jnp.min(x, -1), -1)
        return blk * width + jnp.argmin(jnp.take_along_axis(x, blk[:, None, None], 1)[:, 0], -1)

    fns = {"distances only": d2,
           "argmin": lambda q, d, s: jnp.argmin(d2(q, d, s), -1),
           "top_k(k=1)": lambda q, d, s: jax.lax.top_k(-d2(q, d, s), 1)[1][:, 0],
           "min, then first index equal to it": lambda q, d, s: jnp.argmax(
               (lambda x: x == jnp.min(x, -1, keepdims=True))(d2(q, d, s)), -1),
           "two-level argmin (blocks of 1000)": two_level}
    out, ref = {}, None
    for name, f in fns.items():
        f = jax.jit(f)
        out[name] = 1000 * median_time(lambda: f(q, desc, sq), repeats=5, warmup=1)
        if name != "distances only":
            idx = np.asarray(f(q, desc, sq))
            ref = idx if ref is None else ref
            if not np.array_equal(idx, ref):
                out[name] = f"disagrees with argmin: {idx} vs {ref}"
    return out


def train_step_rates(pre_batch: int, ft_batch: int, size: int, precision: str = "float32", augment_cfg=None) -> dict:
    """Pretraining pairs/s (full ResNet34 + 4 heads) and fine-tuning quadruplets/s (L1 + P1 + PA, homoscedastic)."""
    rng = np.random.default_rng(0)
    dtype = jnp.dtype(precision)
    out = {}
    b, s = pre_batch, size
    model = LayerwiseModel(dtype=dtype)
    batch = {"img_db": jnp.asarray(rng.integers(0, 256, (b, s, s, 3)), jnp.uint8),
             "img_q": jnp.asarray(rng.integers(0, 256, (b, s, s, 3)), jnp.uint8),
             "t": jnp.zeros((b, 3)), "q": jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (b, 1)),
             "seed": jnp.arange(b, dtype=jnp.uint32), "mask": jnp.ones(b)}
    x = batch["img_db"][:1]
    v = model.init(jax.random.key(0), x, x)
    st = S.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                             tx=S.make_optimizer(OptimConfig()))
    step = jax.jit(functools.partial(S.pretrain_step, model=model, beta=1.0, augment_cfg=augment_cfg))
    state = [st]

    def run_pre():
        state[0], m = step(state[0], batch)
        return m["loss"]

    out[f"pretrain_pairs_per_s (batch {b}, {s}x{s}, {precision})"] = b / median_time(run_pre, repeats=3, warmup=1)
    b = ft_batch
    dm = DistilledModel(aux="PA", dtype=dtype)
    qb = {"images": jnp.asarray(rng.integers(0, 256, (b, 4, s, s, 3)), jnp.uint8), "t": jnp.zeros((b, 3, 3)),
          "q": jnp.tile(jnp.array([1.0, 0, 0, 0]), (b, 3, 1)), "alpha": jnp.zeros((b, 3)), "d1": jnp.zeros((b, 3)),
          "d2": jnp.zeros((b, 3)), "swap": jnp.zeros(b, bool), "seed": jnp.arange(b, dtype=jnp.uint32), "mask": jnp.ones(b)}
    dv = dm.init(jax.random.key(0), x, x)
    fst = S.TrainState.create(apply_fn=dm.apply, params={"model": dv["params"], "log_vars": {"pose": jnp.zeros(()), "aux": jnp.zeros(())}},
                              batch_stats=dv["batch_stats"], tx=S.make_optimizer(OptimConfig(optimizer="sgd")))
    fstep = jax.jit(functools.partial(S.finetune_step, model=dm, aux="PA", homoscedastic=True, beta=1.0, margin=0.5,
                                      aux_weight=1.0, augment_cfg=augment_cfg))
    fstate = [fst]

    def run_ft():
        fstate[0], m = fstep(fstate[0], qb)
        return m["loss"]

    out[f"finetune_quadruplets_per_s (batch {b}, {s}x{s}, {precision})"] = b / median_time(run_ft, repeats=3, warmup=1)
    return out


def training_throughput(cfg) -> dict:
    """The default config's batches, float32 and bfloat16 mixed precision, at 32x32 and 64x64; with torch
    installed, the same pretraining step in PyTorch eager (channels-last, Adam) beside ours."""
    out = {}
    b = cfg.pretrain.batch_size
    for size in sorted({cfg.data.image_size, 64}):
        for precision in ("float32", "bfloat16"):
            out.update(train_step_rates(b, cfg.finetune.batch_size, size, precision, cfg.augment))
        try:
            from tools.torch_reference import pretrain_step_rate
        except ImportError:
            out["torch"] = "skipped: torch not installed"
            continue
        key = f"torch_eager_channels_last_pretrain_pairs_per_s (batch {b}, {size}x{size})"
        out[key] = pretrain_step_rate(b, size, median_time)
        out[f"ours_over_torch_pretrain ({size}x{size})"] = out[f"pretrain_pairs_per_s (batch {b}, {size}x{size}, float32)"] / out[key]
    return out


def peak_memory_gb() -> float | str:
    stats = jax.devices()[0].memory_stats() or {}
    return stats["peak_bytes_in_use"] / 2**30 if "peak_bytes_in_use" in stats else "not reported by this backend"


def gpu_section(force: bool = False, size: int | None = None, pre_batch: int | None = None,
                ft_batch: int | None = None, n_db: int = 10_000, encoder_batch: int = 256,
                precisions: tuple[str, ...] = ("float32", "bfloat16")) -> dict:
    """The paper-scale figures on an accelerator: localize at batch 1, encoder throughput, training at the
    paper's batch (128) and size (224x224) in float32 and bfloat16, peak device memory.

    ``force`` and the sizes exist for the test, which runs the same code small on CPU.
    """
    if jax.default_backend() == "cpu" and not force:
        return {"skipped": "no GPU: jax.default_backend() is 'cpu' (install the [cuda] extra on a GPU machine)"}
    paper = load_config("paper")
    size = size or paper.data.image_size
    pre_batch, ft_batch = pre_batch or paper.pretrain.batch_size, ft_batch or paper.finetune.batch_size
    out = {"device": device_name()}
    img = np.random.default_rng(0).integers(0, 256, (size, size, 3)).astype(np.uint8)
    for name, kind, method in (("distillpose", "distilled", "distillpose"), ("nnnet", "layerwise", "nnnet")):
        m = random_model(kind, size)
        db = random_db(m, n_db)
        out[f"localize_{name}_ms_batch1"] = 1000 * median_time(lambda: localize(img, db, method=method).t, repeats=20)
    out["localize_speedup"] = out["localize_nnnet_ms_batch1"] / out["localize_distillpose_ms_batch1"]
    m = random_model("distilled", size)
    xb = jnp.asarray(np.random.default_rng(0).integers(0, 256, (encoder_batch, size, size, 3)), jnp.uint8)
    out[f"encoder_images_per_s (batch {encoder_batch})"] = encoder_batch / median_time(lambda: m.embed_many(xb), repeats=5)
    for precision in precisions:
        try:
            out.update(train_step_rates(pre_batch, ft_batch, size, precision, paper.augment))
        except Exception as e:  # out of memory on a small card: report it, keep the other figures
            out[f"train {precision}"] = f"failed: {type(e).__name__}: {str(e).splitlines()[0]}"
        out[f"peak_memory_gb after {precision} training"] = peak_memory_gb()
    return out


def int8_study(workdir: str, data: str | None = None, calibration: int = 200) -> dict:
    """The int8 encoder (``bin/export --int8``) against float32 on a trained model's own scene: same neighbour,
    final pose medians, descriptor error, ONNX Runtime latency at batch 1 and 32, all measured here."""
    from distillpose_jax import geometry as G
    from distillpose_jax.cli.common import scenes_for
    from distillpose_jax.data.pipeline import ImageStore, network_images
    from distillpose_jax.inference import load_model
    from distillpose_jax.inference.export import evenly_spaced, export, quantize_encoder

    model = load_model(workdir)
    _, scenes, _ = scenes_for(workdir, data)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        export(model, d)
        for name, sc in scenes.items():
            if not sc.test:
                continue
            store = ImageStore({name: sc}, model.image_size, progress=False)
            db_x = network_images(sc.train, model.image_size, store).astype(np.float32)
            q_x = network_images(sc.test, model.image_size, store).astype(np.float32)
            info = quantize_encoder(d, db_x[evenly_spaced(len(db_x), calibration)])
            sess = {k: ort_session(f"{d}/{f}") for k, f in (("float32", "encoder.onnx"), ("int8", "encoder.int8.onnx"))}
            desc = {k: (session_encoder(s_)(db_x), session_encoder(s_)(q_x)) for k, s_ in sess.items()}
            t_db, q_db = np.stack([f.t for f in sc.train]), np.stack([f.q for f in sc.train])
            t_true, q_true = np.stack([f.t for f in sc.test]), np.stack([f.q for f in sc.test])

            def pipeline(db_desc, q_desc):
                idx = np.argmin(np.sum(db_desc**2, 1)[None] - 2 * q_desc @ db_desc.T, 1)
                t_rel, q_rel = (np.asarray(a) for a in model.relative(db_desc[idx], q_desc))
                t, q = (np.asarray(a) for a in G.compose_pose(t_db[idx], q_db[idx], t_rel, q_rel, frame=model.frame))
                return idx, float(np.median(np.asarray(G.translation_error(t, t_true)))), \
                    float(np.median(np.asarray(G.rotation_error_deg(q, q_true))))

            ref_idx, ref_t, ref_r = pipeline(*desc["float32"])
            res = {"queries": int(len(q_x)), "descriptor": info, "float32": {"t_median_m": ref_t, "r_median_deg": ref_r}}
            for label, (dbd, qd) in (("int8 queries, float32 database", (desc["float32"][0], desc["int8"][1])),
                                     ("int8 queries and database", desc["int8"])):
                idx, t, r = pipeline(dbd, qd)
                res[label] = {"same_neighbour_fraction": float(np.mean(idx == ref_idx)), "t_median_m": t,
                              "r_median_deg": r, "t_median_change": t / ref_t - 1, "r_median_change": r / ref_r - 1}
            for k, s_ in sess.items():
                x1, x32 = q_x[:1], q_x[:32]
                res[f"{k}_ms_batch1"] = 1000 * median_time(lambda s_=s_, x1=x1: s_.run(None, {"images": x1})[0], repeats=50)
                res[f"{k}_images_per_s_batch32"] = len(x32) / median_time(
                    lambda s_=s_, x32=x32: s_.run(None, {"images": x32})[0], repeats=10)
            res["int8_speedup_batch1"] = res["float32_ms_batch1"] / res["int8_ms_batch1"]
            res["int8_speedup_batch32"] = res["int8_images_per_s_batch32"] / res["float32_images_per_s_batch32"]
            out[name] = res
    return out


def pipeline_throughput(cfg, n_pairs: int = 2048) -> dict:
    """Pairs/s of the input pipeline alone (memmap gather + labels + swap + device transfer)."""
    s = cfg.data.image_size
    with tempfile.TemporaryDirectory() as d:
        n_img = 1000
        path = f"{d}/img.u8"
        arr = np.memmap(path, np.uint8, "w+", shape=(n_img, s, s, 3))
        arr[:] = np.random.default_rng(0).integers(0, 256, arr.shape)
        arr.flush()

        class Store:
            images = np.memmap(path, np.uint8, "r", shape=(n_img, s, s, 3))

        rng = np.random.default_rng(1)
        q = np.tile([1.0, 0, 0, 0], (n_pairs, 1)).astype(np.float32)
        src = PairSource(Store(), rng.integers(0, n_img, n_pairs), rng.integers(0, n_img, n_pairs),
                         rng.normal(size=(n_pairs, 3)).astype(np.float32), q)
        sampler = EpochSampler(n_pairs, cfg.pretrain.batch_size)
        mesh = parallel.make_mesh()
        t = time.perf_counter()
        for step in range(sampler.steps_per_epoch):
            b = parallel.shard_batch(src.batch(sampler.indices(0, step), 0), mesh)
        jax.block_until_ready(b)
        return {"pipeline_pairs_per_s": sampler.steps_per_epoch * cfg.pretrain.batch_size / (time.perf_counter() - t)}


def mining_throughput(n_frames: int = 1000, candidates: int = 100) -> dict:
    """Bilateral overlaps of a 1000-frame 640x480 scene against 100 candidates each (stride 8)."""

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (n_frames, 60, 80)).astype(np.float32)
    poses = np.tile(np.eye(4, dtype=np.float32), (n_frames, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(n_frames, 3)) * 0.5
    cand = rng.integers(0, n_frames, (n_frames, candidates))
    K = jnp.asarray(SEVEN_SCENES_INTRINSICS.K, jnp.float32)
    chunk = 16
    f = lambda a: bilateral_overlaps(depth[a], poses[a], depth[cand[a]], poses[cand[a]], K, (640, 480), 8)  # noqa: E731
    jax.block_until_ready(f(np.arange(chunk)))
    t = time.perf_counter()
    for start in range(0, n_frames, chunk):
        idx = np.arange(start, start + chunk) % n_frames
        jax.block_until_ready(f(idx))
    return {"mining_1000_frames_100_candidates_s": time.perf_counter() - t}


def _multihost() -> dict:
    from tools.benchmark_multihost import multihost_overhead

    return multihost_overhead()


SECTIONS = ("latency", "encoder", "search", "train", "pipeline", "mining", "gpu", "int8", "multihost")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="benchmark", description=__doc__)
    ap.add_argument("--json", help="write all figures here")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: " + ",".join(SECTIONS))
    ap.add_argument("--section", default="", help="run only these comma-separated sections (gpu: the paper-scale "
                    "figures; runs by itself whenever a GPU is the default backend)")
    ap.add_argument("--workdir", help="section int8: a fine-tuned workdir whose scene the int8 encoder is measured on")
    ap.add_argument("--data", help="section int8: the dataset (default: the one the workdir was trained on)")
    ap.add_argument("--xla-flags", action="store_true",
                    help="also time the L1 encoder under alternative XLA:CPU flag sets (a fresh process each, ~2 min)")
    args = ap.parse_args(argv)
    skip = set(args.skip.split(","))
    only = set(filter(None, args.section.split(",")))
    unknown = (only | skip) - set(SECTIONS) - {""}
    if unknown:
        raise SystemExit(f"error: unknown section(s) {', '.join(sorted(unknown))}; the sections are {', '.join(SECTIONS)}")
    if not only:
        only = (set(SECTIONS) - ({"gpu"} if jax.default_backend() == "cpu" else set())
                - ({"int8"} if not args.workdir else set()) - {"multihost"})  # multihost: on request (~3 min)
    if "int8" in only and not args.workdir:
        raise SystemExit("error: section int8 needs --workdir (a fine-tuned workdir and its scene)")
    cfg = load_config()
    res = {"device": device_name(), "jax": jax.__version__}
    res["params"] = param_counts()
    res["gemm"] = gemm_peaks()
    print("gemm: " + json.dumps(res["gemm"]), flush=True)
    peak = res["gemm"]["peak_gflops"]
    sections = [("latency", lambda: localize_latency()), ("encoder", lambda: encoder_throughput(peak=peak)),
                ("search", nn_search), ("train", lambda: training_throughput(cfg)), ("pipeline", lambda: pipeline_throughput(cfg)),
                ("mining", mining_throughput), ("gpu", gpu_section),
                ("int8", lambda: int8_study(args.workdir, args.data)), ("multihost", _multihost)]
    for name, fn in sections:
        if name in only and name not in skip:
            res[name] = fn()
            print(f"{name}: " + json.dumps(res[name]), flush=True)
    if args.xla_flags:
        from tools.benchmark_xla import xla_flag_study  # imports this module

        res["xla_flags"] = xla_flag_study()
    print(json.dumps(res, indent=1))
    if args.json:
        atomic.write_json(args.json, res, indent=1)


cli = command(main)
