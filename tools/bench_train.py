"""Benchmark sections of training: step rates (CPU and the paper-scale GPU figures), the input pipeline, mining."""

from __future__ import annotations

import functools
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax.infra import parallel
from distillpose_jax.config import RESNET34_BLOCKS, OptimConfig, load_config
from distillpose_jax.data.mining import bilateral_overlaps
from distillpose_jax.data.pipeline import EpochSampler, PairSource
from distillpose_jax.data.cameras import SEVEN_SCENES_INTRINSICS
from distillpose_jax.inference import localize
from distillpose_jax.inference.model import random_model
from distillpose_jax.models import DistilledModel, LayerwiseModel
from distillpose_jax.train import steps

from tools.bench_common import device_name, median_time, peak_memory_gb, random_db


def train_step_rates(pre_batch: int, ft_batch: int, size: int, precision: str = "float32", augment_cfg=None,
                     blocks: tuple[int, ...] = RESNET34_BLOCKS) -> dict:
    """Pretraining pairs/s (full ResNet34 + 4 heads) and fine-tuning quadruplets/s (L1 + P1 + PA, homoscedastic);
    ``blocks`` shortens the stages for the test only (``ModelConfig.stage_blocks``)."""
    rng = np.random.default_rng(0)
    dtype = jnp.dtype(precision)
    out = {}
    b, s = pre_batch, size
    model = LayerwiseModel(dtype=dtype, stage_blocks=blocks)
    batch = {"img_db": jnp.asarray(rng.integers(0, 256, (b, s, s, 3)), jnp.uint8),
             "img_q": jnp.asarray(rng.integers(0, 256, (b, s, s, 3)), jnp.uint8),
             "t": jnp.zeros((b, 3)), "q": jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (b, 1)),
             "seed": jnp.arange(b, dtype=jnp.uint32), "mask": jnp.ones(b)}
    x = batch["img_db"][:1]
    v = model.init(jax.random.key(0), x, x)
    st = steps.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                             tx=steps.make_optimizer(OptimConfig()))
    step = jax.jit(functools.partial(steps.pretrain_step, model=model, beta=1.0, augment_cfg=augment_cfg))
    state = [st]

    def run_pre():
        state[0], m = step(state[0], batch)
        return m["loss"]

    out[f"pretrain_pairs_per_s (batch {b}, {s}x{s}, {precision})"] = b / median_time(run_pre, repeats=3, warmup=1)
    b = ft_batch
    dm = DistilledModel(aux="PA", dtype=dtype, stage_blocks=blocks)
    qb = {"images": jnp.asarray(rng.integers(0, 256, (b, 4, s, s, 3)), jnp.uint8), "t": jnp.zeros((b, 3, 3)),
          "q": jnp.tile(jnp.array([1.0, 0, 0, 0]), (b, 3, 1)), "alpha": jnp.zeros((b, 3)), "d1": jnp.zeros((b, 3)),
          "d2": jnp.zeros((b, 3)), "swap": jnp.zeros(b, bool), "seed": jnp.arange(b, dtype=jnp.uint32), "mask": jnp.ones(b)}
    dv = dm.init(jax.random.key(0), x, x)
    fst = steps.TrainState.create(apply_fn=dm.apply, params={"model": dv["params"], "log_vars": {"pose": jnp.zeros(()), "aux": jnp.zeros(())}},
                              batch_stats=dv["batch_stats"], tx=steps.make_optimizer(OptimConfig(optimizer="sgd")))
    fstep = jax.jit(functools.partial(steps.finetune_step, model=dm, aux="PA", homoscedastic=True, beta=1.0, margin=0.5,
                                      aux_weight=1.0, augment_cfg=augment_cfg))
    fstate = [fst]

    def run_ft():
        fstate[0], m = fstep(fstate[0], qb)
        return m["loss"]

    out[f"finetune_quadruplets_per_s (batch {b}, {s}x{s}, {precision})"] = b / median_time(run_ft, repeats=3, warmup=1)
    return out


def training_throughput(cfg, cpu: dict | None = None) -> dict:
    """The default config's batches, float32 and bfloat16 mixed precision (bfloat16 only on a CPU with bfloat16
    units: without them XLA computes it in float32 and the figure says nothing about the precision), at 32x32 and
    64x64; with torch installed, the same pretraining step in PyTorch eager (channels-last, Adam) beside ours."""
    from tools.bench_common import BF16_UNITS

    out = {}
    b = cfg.pretrain.batch_size
    precisions = ("float32", "bfloat16")
    if cpu is not None and jax.default_backend() == "cpu" and not any(u in cpu["flags"] for u in BF16_UNITS):
        precisions = ("float32",)
        out["bfloat16"] = f"skipped: this CPU has none of {', '.join(BF16_UNITS)}"
    for size in sorted({cfg.data.image_size, 64}):
        for precision in precisions:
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


def gpu_section(force: bool = False, size: int | None = None, pre_batch: int | None = None,
                ft_batch: int | None = None, n_db: int = 10_000, encoder_batch: int = 256,
                precisions: tuple[str, ...] = ("float32", "bfloat16"), blocks: tuple[int, ...] = RESNET34_BLOCKS) -> dict:
    """The paper-scale figures on an accelerator: localize at batch 1, encoder throughput, training at the
    paper's batch (128) and size (224x224) in float32 and bfloat16, peak device memory.

    ``force``, the sizes and ``blocks`` exist for the test, which runs the same code small on CPU.
    """
    if jax.default_backend() == "cpu" and not force:
        return {"skipped": "no GPU: jax.default_backend() is 'cpu' (install the [cuda] extra on a GPU machine)"}
    paper = load_config("paper")
    size = size or paper.data.image_size
    pre_batch, ft_batch = pre_batch or paper.pretrain.batch_size, ft_batch or paper.finetune.batch_size
    out = {"device": device_name()}
    img = np.random.default_rng(0).integers(0, 256, (size, size, 3)).astype(np.uint8)
    for name, kind, method in (("distillpose", "distilled", "distillpose"), ("nnnet", "layerwise", "nnnet")):
        m = random_model(kind, size, blocks=blocks)
        db = random_db(m, n_db)
        out[f"localize_{name}_ms_batch1"] = 1000 * median_time(lambda: localize(img, db, method=method).t, repeats=20)
    out["localize_speedup"] = out["localize_nnnet_ms_batch1"] / out["localize_distillpose_ms_batch1"]
    m = random_model("distilled", size, blocks=blocks)
    xb = jnp.asarray(np.random.default_rng(0).integers(0, 256, (encoder_batch, size, size, 3)), jnp.uint8)
    out[f"encoder_images_per_s (batch {encoder_batch})"] = encoder_batch / median_time(lambda: m.embed_many(xb), repeats=5)
    for precision in precisions:
        try:
            out.update(train_step_rates(pre_batch, ft_batch, size, precision, paper.augment, blocks))
        except Exception as e:  # out of memory on a small card: report it, keep the other figures
            out[f"train {precision}"] = f"failed: {type(e).__name__}: {str(e).splitlines()[0]}"
        out[f"peak_memory_gb after {precision} training"] = peak_memory_gb()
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
