"""Benchmark sections of inference: localize latency, the encoder against the peak, database building, the
nearest-neighbour search, and the int8 encoder on a trained model's scene."""

from __future__ import annotations

import itertools
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax.inference import localize
from distillpose_jax.inference.model import embed_map_fn, random_model
from distillpose_jax.deploy.onnx import ort_session
from distillpose_jax.inference.search import (
    nearest_neighbours_chunked,
    squared_distances,
)

from tools.bench_common import L1_GFLOP_224, median_time, random_db, times_of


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


def int8_study(workdir: str, data: str | None = None, calibration: int = 200) -> dict:
    """The int8 encoder (``bin/export --int8``) against float32 on a trained model's own scene: same neighbour,
    final pose medians, descriptor error, ONNX Runtime latency at batch 1 and 32, all measured here."""
    from distillpose_jax import geometry
    from distillpose_jax.cli.common import scenes_for
    from distillpose_jax.data.images import network_images
    from distillpose_jax.data.pipeline import ImageStore
    from distillpose_jax.inference import build_database, load_model, localize
    from distillpose_jax.deploy.export import evenly_spaced, export, quantize_encoder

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
            q_x = network_images(sc.test, model.image_size, store)
            info = quantize_encoder(d, db_x[evenly_spaced(len(db_x), calibration)])
            files = {k: f"{d}/{f}" for k, f in (("float32", "encoder.onnx"), ("int8", "encoder.int8.onnx"))}
            sess = {k: ort_session(f) for k, f in files.items()}
            dbs = {k: build_database(model, sc.train, store=store, encoder=f, progress=False) for k, f in files.items()}
            t_true, q_true = np.stack([f.t for f in sc.test]), np.stack([f.q for f in sc.test])

            def pipeline(db_kind, query_kind):  # the deployed path: localize with an exported encoder file
                p = localize(q_x, dbs[db_kind], backend=files[query_kind])
                return p.index, float(np.median(np.asarray(geometry.translation_error(p.t, t_true)))), \
                    float(np.median(np.asarray(geometry.rotation_error_deg(p.q, q_true))))

            ref_idx, ref_t, ref_r = pipeline("float32", "float32")
            res = {"queries": int(len(q_x)), "descriptor": info, "float32": {"t_median_m": ref_t, "r_median_deg": ref_r}}
            for label, kinds in (("int8 queries, float32 database", ("float32", "int8")),
                                 ("int8 queries and database", ("int8", "int8"))):
                idx, t, r = pipeline(*kinds)
                res[label] = {"same_neighbour_fraction": float(np.mean(idx == ref_idx)), "t_median_m": t,
                              "r_median_deg": r, "t_median_change": t / ref_t - 1, "r_median_change": r / ref_r - 1}
            q_x = q_x.astype(np.float32)
            for k, s_ in sess.items():
                x1, x32 = q_x[:1], q_x[:32]
                res[f"{k}_ms_batch1"] = 1000 * median_time(lambda s_=s_, x1=x1: s_.run(None, {"images": x1})[0], repeats=50)
                res[f"{k}_images_per_s_batch32"] = len(x32) / median_time(
                    lambda s_=s_, x32=x32: s_.run(None, {"images": x32})[0], repeats=10)
            res["int8_speedup_batch1"] = res["float32_ms_batch1"] / res["int8_ms_batch1"]
            res["int8_speedup_batch32"] = res["int8_images_per_s_batch32"] / res["float32_images_per_s_batch32"]
            out[name] = res
    return out


def checkpoint_restore(repeats: int = 5) -> dict:
    """What inference pays to read a pretraining checkpoint: the weights only (``checkpoint.restore_raw``, what
    ``load_model`` and distillation use) against the whole train state with both Adam moments (what resuming
    reads), from one random ResNet34 pretraining state saved once; medians, the two interleaved."""
    import optax

    from distillpose_jax import checkpoint
    from distillpose_jax.models import LayerwiseModel
    from distillpose_jax.train.steps import TrainState

    model = LayerwiseModel()
    x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    v = model.init(jax.random.key(0), x, x)
    state = TrainState.create(apply_fn=None, params={"model": v["params"]}, tx=optax.adam(1e-3), batch_stats=v["batch_stats"])
    state = jax.device_put(state)  # every leaf an array (the step counter too), as training's state is
    abstract = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=a.sharding), state)
    with tempfile.TemporaryDirectory() as d:
        mgr = checkpoint.checkpoint_manager(d)
        checkpoint.save_checkpoint(mgr, 1, state, {"step": 1, "stage": "pretrain"})

        def whole():
            step, _, _ = checkpoint.restore_intact(mgr, d, abstract)
            assert step == 1

        weights, full = [], []
        for _ in range(repeats):
            weights.append(median_time(lambda: checkpoint.restore_raw(d), repeats=1, warmup=0))
            full.append(median_time(whole, repeats=1, warmup=0))
        mgr.close()
    w, f = float(np.median(weights)), float(np.median(full))
    return {"weights_only_s": w, "whole_state_s": f, "whole_over_weights": f / w}


# The settings offered for speed on a database with depth (docs/usage.md, "Your own scene"): one pass, one round
# of matches by projection, 1,500 query keypoints (fold a's lever table: docs/benchmarks.md, "The PnP query's levers").
FASTER = {"second_pass": False, "guided_rounds": ((3, 64),), "query_features": 1500}


def pnp_latency(workdir: str, data: str | None = None, queries: int = 60) -> dict:
    """``localize(..., refine='pnp')`` against the encoder alone and the paper's ``localize`` on a scene of
    full-resolution colour frames (``data``; default the workdir's own), side by side in one process: per-query
    latency of each (the median; the refinement's 90th percentile too: the slow queries are the solves with few
    inliers), their ratios, what the refinement spends on the query's ORB keypoints alone
    (``solve.keypoints``), without its matches by projection (``PnPSettings.guided_rounds`` none: the step's
    cost as a ratio in the same run) and with OpenCV's classic RANSAC loop (``PnPSettings.ransac``: USAC's gain as a
    ratio in the same run), with the settings offered for speed (``FASTER``), and the database's geometry build per frame (keypoints, points, vocabulary).
    The encoder is the workdir's: the paper's has 3 blocks in stage 1 (``encoder_blocks``); a ``configs/tiny.py``
    workdir has 1 unless trained with ``--set model.stage_blocks=3,4,6,3``."""
    import time

    from distillpose_jax.cli.common import scenes_for
    from distillpose_jax.data.sevenscenes import load_color
    from distillpose_jax.inference import Localizer, build_database, load_model, preprocess
    from distillpose_jax.pnp import solve
    from distillpose_jax.localize_options import LocalizeOptions

    model = load_model(workdir)
    _, scenes, _ = scenes_for(workdir, data)
    out = {}
    for name, sc in scenes.items():
        if not sc.test:
            continue
        plain_db = build_database(model, sc.train, progress=False)
        start = time.perf_counter()
        geo = solve.build_geometry(sc.train, sc.color_camera, sc.intrinsics, use_depth=not sc.sparse_depth,
                                       progress=False)
        build = (time.perf_counter() - start) / len(sc.train)
        plain_db.geometry = geo
        loc = Localizer(model, plain_db)
        imgs = [load_color(f.color_path) for f in sc.test[:queries]]
        small = [preprocess(im[None], model.image_size) for im in imgs]
        it = itertools.count()

        def one(refine, pnp=None):  # a different query each repeat: PnP's time depends on the image
            return loc(imgs[next(it) % len(imgs)], LocalizeOptions(refine=refine, pnp=pnp)).t

        encoder = median_time(lambda: np.asarray(model.embed(small[next(it) % len(small)])), repeats=len(imgs))
        plain = median_time(lambda: one(None), repeats=len(imgs))
        refined_times = times_of(lambda: one("pnp"), repeats=len(imgs))  # the median and the slow queries' tail
        refined = float(np.median(refined_times))
        unguided = median_time(lambda: one("pnp", solve.PnPSettings(guided_rounds=())), repeats=len(imgs))
        classic = median_time(lambda: one("pnp", solve.PnPSettings(ransac="classic")), repeats=len(imgs))
        faster_times = times_of(lambda: one("pnp", solve.PnPSettings(**FASTER)), repeats=len(imgs))
        faster = float(np.median(faster_times))
        orb = median_time(lambda: solve.keypoints(imgs[next(it) % len(imgs)]), repeats=len(imgs))
        out[name] = {"queries": len(imgs), "image": list(imgs[0].shape[:2]), "database_frames": len(sc.train),
                     "points": geo.point_kind, "encoder_ms": 1000 * encoder,
                     "encoder_blocks": list(model.model.stage_blocks[:model.layer]), "localize_ms": 1000 * plain,
                     "localize_pnp_ms": 1000 * refined, "localize_pnp_p90_ms": 1000 * float(np.percentile(refined_times, 90)),
                     "pnp_over_encoder": refined / encoder,
                     "pnp_over_localize": refined / plain, "localize_pnp_unguided_ms": 1000 * unguided,
                     "pnp_over_unguided": refined / unguided, "localize_pnp_classic_ransac_ms": 1000 * classic,
                     "pnp_over_classic_ransac": refined / classic, "localize_pnp_faster_ms": 1000 * faster,
                     "localize_pnp_faster_p90_ms": 1000 * float(np.percentile(faster_times, 90)),
                     "faster_over_encoder": faster / encoder, "faster_over_orb": faster / orb,
                     "pnp_over_orb": refined / orb, "query_orb_ms": 1000 * orb,
                     "geometry_build_ms_per_frame": 1000 * build}
    return out
