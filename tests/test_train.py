import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax.config import AUX_CHOICES, ConfigError, apply_overrides
from distillpose_jax.train import loop
from distillpose_jax.train import steps as S

ROOT = Path(__file__).resolve().parents[1]


def test_pretrain_writes_the_workdir(pretrained, tiny_cfg):
    assert loop.checkpoint_manager(pretrained, read_only=True).latest_step() == 24  # 96 pairs / batch 4
    run = json.loads((pretrained / "run.json").read_text())
    assert run["stage"] == "pretrain" and run["config"]["data"]["image_size"] == 32
    lines = [json.loads(line) for line in (pretrained / "metrics.jsonl").read_text().splitlines()]
    assert any("val" in r and "P4_t" in r["val"] for r in lines)
    assert all(np.isfinite(r["loss"]) for r in lines if "loss" in r)
    from distillpose_jax.train.tensorboard import read_scalars
    (event,) = list((pretrained / "tb").glob("events.out.tfevents.*"))
    tags = {tag for _, tag, _ in read_scalars(event)}
    assert {"loss", "loss_P1", "pairs_per_s", "val.P1_t"} <= tags


@pytest.mark.slow
@pytest.mark.parametrize("aux", [None] + list(AUX_CHOICES))
@pytest.mark.parametrize("homoscedastic", [False, True])
def test_finetune_every_variant_end_to_end(pretrained, tiny_cfg, aux, homoscedastic, tmp_path):
    if homoscedastic and aux is None:
        with pytest.raises(ConfigError, match="needs --aux"):
            loop.run_finetune(tiny_cfg, tmp_path / "ft", pretrained, None, True, progress=False)
        return
    cfg = apply_overrides(tiny_cfg, ["finetune.epochs=1"])
    out = loop.run_finetune(cfg, tmp_path / "ft", pretrained, aux, homoscedastic, progress=False)
    params = out["state"].params
    assert ("log_vars" in params) == homoscedastic
    head = {"PA": "PA", "PF": "PF"}.get(aux)
    assert (head in params["model"]) if head else set(params["model"]) == {"encoder", "P1"}
    recs = [json.loads(line) for line in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in recs if "loss" in r][-1]
    assert np.isfinite(last["loss"]) and np.isfinite(out["val"]["P1_t"])
    if aux:
        assert f"loss_{aux}" in last
    if homoscedastic:
        assert "log_var_pose" in last and last["log_var_pose"] != 0.0  # learnt, and logged


def test_distilled_start_equals_pretrained_stage1(pretrained, tiny_cfg):
    raw, meta = loop.restore_raw(pretrained)
    v = loop.distill(pretrained, tiny_cfg, "PA")
    np.testing.assert_array_equal(v["params"]["P1"]["out"]["kernel"], raw["params"]["model"]["P1"]["out"]["kernel"])
    np.testing.assert_array_equal(v["batch_stats"]["encoder"]["layer1_2"]["bn2"]["var"],
                                  raw["batch_stats"]["encoder"]["layer1_2"]["bn2"]["var"])
    assert "layer2_0" not in v["params"]["encoder"] and "PA" in v["params"]


def test_distill_stage_is_a_loadable_workdir(pretrained, tiny_cfg, tmp_path):
    from distillpose_jax.localization import load_model, save_variables

    save_variables(tmp_path / "distilled", loop.distill(pretrained, tiny_cfg), tiny_cfg, source=str(pretrained))
    m = load_model(tmp_path / "distilled")
    raw, _ = loop.restore_raw(pretrained)
    assert m.kind == "distilled" and m.descriptor_dim == 64
    np.testing.assert_array_equal(m.variables["params"]["P1"]["hidden"]["kernel"],
                                  raw["params"]["model"]["P1"]["hidden"]["kernel"])


def test_loss_decreases_on_a_fixed_batch():
    from distillpose_jax.config import OptimConfig
    from distillpose_jax.models import LayerwiseModel

    model = LayerwiseModel()
    rng = np.random.default_rng(0)
    batch = {"img_db": jnp.asarray(rng.integers(0, 256, (4, 32, 32, 3)), jnp.uint8),
             "img_q": jnp.asarray(rng.integers(0, 256, (4, 32, 32, 3)), jnp.uint8),
             "t": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
             "q": jnp.asarray([[1.0, 0, 0, 0]] * 4, jnp.float32), "seed": jnp.arange(4, dtype=jnp.uint32),
             "mask": jnp.ones(4)}
    x = batch["img_db"][:1]
    v = model.init(jax.random.key(0), x, x)
    state = S.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                                tx=S.make_optimizer(OptimConfig(lr=1e-3)))
    step = jax.jit(lambda s, b: S.pretrain_step(s, b, model=model, beta=1.0, augment_cfg=None))
    losses = []
    for _ in range(30):
        state, m = step(state, batch)
        losses.append(float(m["loss"]))
    assert losses[-1] < 0.5 * losses[0], losses


def test_resume_equals_uninterrupted(tiny_cfg, tmp_path):
    cfg = apply_overrides(tiny_cfg, ["run.checkpoint_every=1000"])
    full = loop.run_pretrain(cfg, tmp_path / "a", progress=False)
    part = loop.run_pretrain(cfg, tmp_path / "b", progress=False, stop_after=7)  # Ctrl-C after 7 steps
    assert part["interrupted"] and part["step"] == 7
    resumed = loop.run_pretrain(cfg, tmp_path / "b", progress=False)
    assert resumed["step"] == full["step"] > 7
    chex_equal = jax.tree_util.tree_map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)),
                                        full["state"].params, resumed["state"].params)
    assert all(jax.tree_util.tree_leaves(chex_equal))
    for a, b in zip(jax.tree_util.tree_leaves(full["state"].opt_state), jax.tree_util.tree_leaves(resumed["state"].opt_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_nan_stops_with_the_step_and_keeps_the_last_checkpoint(tiny_cfg, tmp_path, monkeypatch):
    from distillpose_jax.data import pipeline

    cfg = apply_overrides(tiny_cfg, ["run.log_every=1", "run.checkpoint_every=2"])
    original = pipeline.PairSource.batch
    calls = {"n": 0}

    def poisoned(self, indices, epoch):
        b = original(self, indices, epoch)
        calls["n"] += 1
        if calls["n"] == 5:
            b["t"] = b["t"] * np.nan
        return b

    monkeypatch.setattr(pipeline.PairSource, "batch", poisoned)
    with pytest.raises(loop.TrainingDivergedError, match=r"by step 5 .*last good checkpoint \(step 4\) is intact"):
        loop.run_pretrain(cfg, tmp_path / "nan", progress=False)
    raw, meta = loop.restore_raw(tmp_path / "nan")
    assert meta["step"] == 4
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(raw["params"]))


def test_config_validation(tiny_cfg, pretrained, tmp_path):
    with pytest.raises(ConfigError, match=r"unknown config key 'pretrain.lrr'; valid keys here: pretrain.optimizer"):
        apply_overrides(tiny_cfg, ["pretrain.lrr=1"])
    with pytest.raises(ConfigError, match="expected int"):
        apply_overrides(tiny_cfg, ["pretrain.batch_size=many"])
    with pytest.raises(ConfigError, match="optimizer must be one of"):
        apply_overrides(tiny_cfg, ["finetune.optimizer=lamb"])
    with pytest.raises(ConfigError, match=r"--aux must be one of PA, PF, EA, EF, ATL, FTL"):
        loop.run_finetune(tiny_cfg, tmp_path / "x", pretrained, "XX", False, progress=False)
    # A workdir of another stage, or trained with another config, is refused.
    with pytest.raises(loop.WorkdirError, match="stage='pretrain'"):
        loop.run_finetune(tiny_cfg, pretrained, pretrained, "PA", False, progress=False)
    with pytest.raises(loop.WorkdirError, match=r"different config \(pretrain.lr: 0.001 -> 0.5\)"):
        loop.run_pretrain(apply_overrides(tiny_cfg, ["pretrain.lr=0.5"]), pretrained, progress=False)


def test_cli_rejects_bad_combinations(tmp_path):
    env = dict(os.environ, DISTILLPOSE_CACHE=str(tmp_path))
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "train"), "--stage", "pretrain", "--aux", "PA"],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 2 and "error: --aux and --homoscedastic belong to --stage finetune" in r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "train"), "--stage", "finetune", "--aux", "QQ"],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 2 and "PA, PF, EA, EF, ATL, FTL" in r.stderr


FOUR_DEVICES = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import functools, json, sys
    import jax, jax.numpy as jnp, numpy as np
    from distillpose_jax import parallel
    from distillpose_jax.config import OptimConfig
    from distillpose_jax.models import LayerwiseModel
    from distillpose_jax.train import steps as S
    assert jax.device_count() == 4, jax.devices()
    model = LayerwiseModel()
    rng = np.random.default_rng(0)
    batch = {"img_db": rng.integers(0, 256, (8, 32, 32, 3)).astype(np.uint8),
             "img_q": rng.integers(0, 256, (8, 32, 32, 3)).astype(np.uint8),
             "t": rng.normal(size=(8, 3)).astype(np.float32), "q": np.tile([[1.0, 0, 0, 0]], (8, 1)).astype(np.float32),
             "seed": np.arange(8, dtype=np.uint32), "mask": np.ones(8, np.float32)}
    x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
    def init():
        v = model.init(jax.random.key(0), x, x)
        return S.TrainState.create(apply_fn=model.apply, params={"model": v["params"]}, batch_stats=v["batch_stats"],
                                   tx=S.make_optimizer(OptimConfig(optimizer="sgd", lr=1e-2, momentum=0.0)))
    # SGD, not Adam: Adam divides by sqrt(v) and so amplifies float reassociation noise in tiny gradients.
    step = functools.partial(S.pretrain_step, model=model, beta=1.0, augment_cfg=None)
    results = []
    p0 = jax.device_get(init().params)
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = parallel.make_mesh(devices)
        rep, data = parallel.replicated(mesh), parallel.batch_sharded(mesh)
        state = jax.jit(init, out_shardings=rep)()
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


def test_sharded_step_on_four_devices_equals_single_device():
    r = subprocess.run([sys.executable, "-c", FOUR_DEVICES], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("OK")
