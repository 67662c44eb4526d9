"""Pure steps: the loss falls on a fixed batch, jit equals eager, and the sharded step equals one device."""

import functools
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax.config import OptimConfig, load_config
from distillpose_jax.models import DistilledModel, LayerwiseModel
from distillpose_jax.train import steps

ROOT = Path(__file__).resolve().parents[2]


def _pair_batch(n=4, size=32, seed=0):
    rng = np.random.default_rng(seed)
    return {"img_db": jnp.asarray(rng.integers(0, 256, (n, size, size, 3)), jnp.uint8),
            "img_q": jnp.asarray(rng.integers(0, 256, (n, size, size, 3)), jnp.uint8),
            "t": jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
            "q": jnp.asarray([[1.0, 0, 0, 0]] * n, jnp.float32), "seed": jnp.arange(n, dtype=jnp.uint32),
            "mask": jnp.ones(n)}


def _quad_batch(b=2, size=32, seed=0):
    """A quadruplet batch (anchor + 3 partners) with random images and labels; every second example swapped."""
    rng = np.random.default_rng(seed)
    return {"images": jnp.asarray(rng.integers(0, 256, (b, 4, size, size, 3)), jnp.uint8),
            "t": jnp.asarray(rng.normal(size=(b, 3, 3)), jnp.float32),
            "q": jnp.asarray(np.tile([1.0, 0, 0, 0], (b, 3, 1)), jnp.float32),
            "alpha": jnp.asarray(rng.uniform(size=(b, 3)), jnp.float32),
            "d1": jnp.asarray(rng.uniform(size=(b, 3)), jnp.float32),
            "d2": jnp.asarray(rng.uniform(size=(b, 3)), jnp.float32),
            "swap": jnp.arange(b) % 2 == 1, "seed": jnp.arange(b, dtype=jnp.uint32),
            "mask": jnp.ones(b)}


# The tiny config's shortened stages (one block each): these tests check the steps' mechanics, which do not depend
# on how many blocks a stage has, and the full ResNet34 compiles several times longer (test_models.py counts its
# parameters; test_convert.py loads torchvision's weights into it).
BLOCKS = load_config("tiny").model.stage_blocks


def test_loss_decreases_on_a_fixed_batch():
    model = LayerwiseModel(stage_blocks=BLOCKS)
    batch = _pair_batch()
    x = batch["img_db"][:1]
    v = jax.jit(model.init)(jax.random.key(0), x, x)  # jitted: the init op by op takes longer than compiling it
    state = steps.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                                tx=steps.make_optimizer(OptimConfig(lr=1e-3)))
    step = jax.jit(lambda s, b: steps.pretrain_step(s, b, model=model, beta=1.0, augment_cfg=None))
    losses = []
    for _ in range(20):  # the loss is under half its start by step 12 (seen: 17.8 -> 8.1; 5.8 at step 20)
        state, m = step(state, batch)
        losses.append(float(m["loss"]))
    assert losses[-1] < 0.5 * losses[0], losses



def test_bfloat16_mixed_precision_keeps_float32_weights_and_finite_losses():
    """precision='bfloat16': same variables, float32 params / BN statistics / heads, loss near float32's.

    On the distilled model (stage 1 + P1 + PA): the encoder code is the layerwise model's, and one stage
    compiles in seconds where four take a minute.
    """
    b = 2
    batch = _quad_batch(b, seed=5)
    x = batch["images"][:1, 0]
    f32, bf16 = DistilledModel(aux="PA", stage_blocks=BLOCKS), DistilledModel(aux="PA", dtype=jnp.bfloat16, stage_blocks=BLOCKS)
    v = f32.init(jax.random.key(0), x, x)
    chex.assert_trees_all_equal_shapes_and_dtypes(v, bf16.init(jax.random.key(0), x, x))
    out = bf16.apply(v, batch["images"][:, 0], batch["images"][:, 1])
    chex.assert_type([out["features_db"], out["pose"][0], out["pose"][1], out["aux"]], jnp.float32)
    chex.assert_shape([out["features_db"], out["pose"][0]], [(b, 64), (b, 3)])
    losses = {}
    for name, model in (("f32", f32), ("bf16", bf16)):
        state = steps.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                                    tx=steps.make_optimizer(OptimConfig(optimizer="sgd", lr=1e-3)))
        step = functools.partial(steps.finetune_step, model=model, aux="PA", homoscedastic=False, beta=1.0, margin=0.5,
                                 aux_weight=1.0, augment_cfg=None)
        state, m = jax.jit(step)(state, batch)
        chex.assert_trees_all_equal_dtypes(state.params, {"model": v["params"]})  # float32 master weights
        chex.assert_trees_all_equal_dtypes(state.batch_stats, v["batch_stats"])
        chex.assert_tree_all_finite((state.params, state.batch_stats, m["loss"]))
        losses[name] = float(m["loss"])
    np.testing.assert_allclose(losses["bf16"], losses["f32"], rtol=5e-2)


def test_precision_is_validated():
    from distillpose_jax.config import ConfigError, apply_overrides, load_config

    assert apply_overrides(load_config("tiny"), ["finetune.precision=bfloat16"]).finetune.precision == "bfloat16"
    with pytest.raises(ConfigError, match=r"^pretrain.precision must be one of float32, bfloat16, got 'float16'$"):
        apply_overrides(load_config("tiny"), ["pretrain.precision=float16"])


class FinetuneStepJit(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_finetune_loss_jit_and_eager_agree_for_every_aux(self):
        from distillpose_jax.auxiliary import AUX_NAMES, get

        batch = _quad_batch(2, seed=2)
        for aux in AUX_NAMES:
            model = DistilledModel(aux=aux if get(aux).head_outputs else None, stage_blocks=BLOCKS)
            x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
            v = model.init(jax.random.key(0), x, x)
            params = {"model": v["params"]}
            kw = dict(model=model, aux=aux, homoscedastic=False, beta=1.0, margin=0.5, aux_weight=1.0, augment_cfg=None)
            fn = self.variant(functools.partial(steps.finetune_loss, **kw))
            loss, (_, metrics) = fn(params, v["batch_stats"], batch)
            with jax.disable_jit():
                ref, (_, ref_m) = steps.finetune_loss(params, v["batch_stats"], batch, **kw)
            np.testing.assert_allclose(float(loss), float(ref), rtol=1e-4)
            np.testing.assert_allclose(float(metrics[f"loss_{aux}"]), float(ref_m[f"loss_{aux}"]), rtol=1e-4)
            assert float(metrics[f"loss_{aux}"]) >= 0.0


FOUR_DEVICES = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import functools, json, sys
    import jax, jax.numpy as jnp, numpy as np
    from distillpose_jax.infra import parallel
    from distillpose_jax.config import OptimConfig, load_config
    from distillpose_jax.models import LayerwiseModel
    from distillpose_jax.train import steps
    assert jax.device_count() == 4, jax.devices()
    model = LayerwiseModel(stage_blocks=load_config("tiny").model.stage_blocks)  # as BLOCKS above
    rng = np.random.default_rng(0)
    batch = {"img_db": rng.integers(0, 256, (8, 32, 32, 3)).astype(np.uint8),
             "img_q": rng.integers(0, 256, (8, 32, 32, 3)).astype(np.uint8),
             "t": rng.normal(size=(8, 3)).astype(np.float32), "q": np.tile([[1.0, 0, 0, 0]], (8, 1)).astype(np.float32),
             "seed": np.arange(8, dtype=np.uint32), "mask": np.ones(8, np.float32)}
    x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    def init():
        v = model.init(jax.random.key(0), x, x)
        return steps.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                                   tx=steps.make_optimizer(OptimConfig(optimizer="sgd", lr=1e-2, momentum=0.0)))
    # SGD, not Adam: Adam divides by sqrt(v) and so amplifies float reassociation noise in tiny gradients.
    step = functools.partial(steps.pretrain_step, model=model, beta=1.0, augment_cfg=None)
    results = []
    # One jitted init (compiled once), replicated onto each mesh: both runs start from the same state
    host = jax.device_get(jax.jit(init)())
    p0 = host.params
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = parallel.make_mesh(devices)
        rep, data = parallel.replicated(mesh), parallel.batch_sharded(mesh)
        state = jax.device_put(host, rep)
        sb = parallel.shard_batch(batch, mesh)
        assert len(sb["img_db"].sharding.device_set) == len(devices)
        fn = jax.jit(step, in_shardings=(rep, data), out_shardings=(rep, rep))
        state, m = fn(state, sb)  # the loss of this step is the forward pass: BatchNorm over all 8 pairs
        results.append((jax.device_get(state.params), jax.device_get(state.batch_stats), float(m["loss"])))
    (p1, b1, l1), (p4, b4, l4) = results
    np.testing.assert_allclose(l1, l4, rtol=1e-5)  # per-device BatchNorm (2 pairs each) would differ by far more
    # The sharded update equals the single-device one to 1% of the update itself, leaf by leaf
    # (the rest is float reassociation of the sharded sums).
    for a0, a, b in zip(jax.tree_util.tree_leaves(p0), jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p4)):
        assert np.linalg.norm(a - b) <= 1e-2 * np.linalg.norm(a - a0) + 1e-7, (np.linalg.norm(a - b), np.linalg.norm(a - a0))
    for a, b in zip(jax.tree_util.tree_leaves(b1), jax.tree_util.tree_leaves(b4)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)  # running BatchNorm statistics
    print("OK", l1, l4)
""")


@pytest.mark.slow
def test_sharded_step_on_four_devices_equals_single_device():
    r = subprocess.run([sys.executable, "-c", FOUR_DEVICES], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("OK")


@pytest.mark.parametrize("optimizer", ["adam", "sgd"])
def test_weight_decay_is_decoupled_and_skips_the_log_variances(optimizer):
    # One step by hand: Adam's first step moves each weight by lr * g / (|g| + eps); the decay then adds
    # lr * wd * w whatever the gradient (coupled L2 would go through Adam's normalisation instead).
    lr, wd = 0.1, 0.5
    params = {"model": {"w": jnp.array([1.0, -2.0, 3.0])}, "log_vars": {"pose": jnp.array(1.0)}}
    grads = {"model": {"w": jnp.array([0.5, 0.0, -1.0])}, "log_vars": {"pose": jnp.array(0.0)}}
    tx = steps.make_optimizer(OptimConfig(optimizer=optimizer, lr=lr, momentum=0.9, weight_decay=wd))
    upd, _ = tx.update(grads, tx.init(params), params)
    g, w = np.asarray(grads["model"]["w"]), np.asarray(params["model"]["w"])
    step = g / (np.abs(g) + 1e-8) if optimizer == "adam" else g
    np.testing.assert_allclose(np.asarray(upd["model"]["w"]), -lr * (step + wd * w), rtol=1e-5, atol=1e-6)
    assert float(upd["log_vars"]["pose"]) == 0.0


def test_equal_settings_share_one_jitted_step_and_others_do_not():
    """A second run of one configuration in a process (a study's seeds, a resumed run) reuses the traced, compiled
    step: equal settings bind equal steps, the same optimizer and the same module (a TrainState holds
    ``model.apply``, whose equality is its module's identity)."""
    from distillpose_jax.infra import parallel
    from distillpose_jax.models import distilled_model, layerwise_model
    from distillpose_jax.config import apply_overrides, load_config
    from distillpose_jax.train import trainer

    cfg = load_config("tiny")
    assert layerwise_model(cfg) is layerwise_model(cfg) and layerwise_model(cfg, "bfloat16") is not layerwise_model(cfg)
    assert distilled_model(cfg) is not distilled_model(apply_overrides(cfg, ["aux.name=PA"]))
    assert steps.make_optimizer(cfg.pretrain) is steps.make_optimizer(cfg.pretrain)
    traces = []

    def step(state, batch, *, k):
        traces.append(k)
        return state + 1, {"x": jnp.sum(batch["x"]) * k}

    mesh = parallel.make_mesh()
    rep, data = parallel.replicated(mesh), parallel.batch_sharded(mesh)
    first, again, other = (trainer._jitted(steps.bind(step, k=k), rep, data, step=True) for k in (2.0, 2.0, 3.0))
    assert first is again and first is not other
    batch = {"x": np.ones((4,), np.float32)}
    for fn in (first, again, first):
        s, m = fn(jnp.zeros(()), batch)
    other(jnp.zeros(()), batch)
    assert traces == [2.0, 3.0] and float(s) == 1.0 and float(m["x"]) == 8.0
    with pytest.raises(TypeError, match="step: setting 'k' is not hashable \\(ndarray\\); pass arrays in the batch or"):
        steps.bind(step, k=np.ones(1))
