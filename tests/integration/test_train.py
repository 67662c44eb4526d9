import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from distillpose_jax import checkpoint
from distillpose_jax import workdir as workdirs
from distillpose_jax.auxiliary import AUX_NAMES
from distillpose_jax.config import ConfigError, apply_overrides
from distillpose_jax.train import TrainingDivergedError, distill, run_finetune, run_pretrain

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def test_pretrain_writes_the_workdir(pretrained, tiny_cfg):
    assert checkpoint.checkpoint_manager(pretrained, read_only=True).latest_step() == 24  # 96 pairs / batch 4
    run = json.loads((pretrained / "run.json").read_text())
    assert run["stage"] == "pretrain" and run["config"]["data"]["image_size"] == 32
    lines = [json.loads(line) for line in (pretrained / "metrics.jsonl").read_text().splitlines()]
    assert any("val" in r and "P4_t" in r["val"] for r in lines)
    assert all(np.isfinite(r["loss"]) for r in lines if "loss" in r)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (_,) = list((pretrained / "tb").glob("events.out.tfevents.*"))
    events = EventAccumulator(str(pretrained / "tb"))  # TensorBoard's own reader
    events.Reload()
    assert {"loss", "loss_P1", "pairs_per_s", "val.P1_t"} <= set(events.Tags()["scalars"])
    loss_steps = [e.step for e in events.Scalars("loss")]
    assert loss_steps == sorted(loss_steps) and loss_steps[-1] <= 24
    logged = [r for r in lines if "loss" in r]
    np.testing.assert_allclose([e.value for e in events.Scalars("loss")], [r["loss"] for r in logged], rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("aux", [None] + list(AUX_NAMES))
@pytest.mark.parametrize("homoscedastic", [False, True])
def test_finetune_every_variant_end_to_end(pretrained, tiny_cfg, aux, homoscedastic, tmp_path):
    if homoscedastic and aux is None:
        with pytest.raises(ConfigError, match="needs --aux"):
            apply_overrides(tiny_cfg, ["aux.homoscedastic=true"])
        return
    cfg = apply_overrides(tiny_cfg, [f"aux.name={aux or ''}", f"aux.homoscedastic={homoscedastic}"])
    out = run_finetune(cfg, tmp_path / "ft", pretrained, progress=False)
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
    raw, meta = checkpoint.restore_raw(pretrained)
    v = distill(pretrained, apply_overrides(tiny_cfg, ["aux.name=PA"]))
    np.testing.assert_array_equal(v["params"]["P1"]["out"]["kernel"], raw["params"]["model"]["P1"]["out"]["kernel"])
    last = f"layer1_{tiny_cfg.model.stage_blocks[0] - 1}"  # stage 1's last block
    np.testing.assert_array_equal(v["batch_stats"]["encoder"][last]["bn2"]["var"],
                                  raw["batch_stats"]["encoder"][last]["bn2"]["var"])
    assert "layer2_0" not in v["params"]["encoder"] and "PA" in v["params"]


def test_distill_stage_is_a_loadable_workdir(pretrained, tiny_cfg, tmp_path):
    from distillpose_jax.inference import load_model

    checkpoint.save_variables(tmp_path / "distilled", distill(pretrained, tiny_cfg), tiny_cfg, source=str(pretrained))
    m = load_model(tmp_path / "distilled")
    raw, _ = checkpoint.restore_raw(pretrained)
    assert m.kind == "distilled" and m.descriptor_dim == 64
    np.testing.assert_array_equal(m.variables["params"]["P1"]["hidden"]["kernel"],
                                  raw["params"]["model"]["P1"]["hidden"]["kernel"])


def test_resume_equals_uninterrupted(tiny_cfg, tmp_path):
    # a third of a pass (8 of 24 steps per pass): the resume lands mid-epoch, as the point is, and between
    # two validations
    cfg = apply_overrides(tiny_cfg, ["pretrain.steps=8", "run.checkpoint_every=1000", "run.eval_every=4"])
    full = run_pretrain(cfg, tmp_path / "a", progress=False)
    part = run_pretrain(cfg, tmp_path / "b", progress=False, stop_after=3)  # stopped after 3 steps
    assert part["interrupted"] and part["step"] == 3
    resumed = run_pretrain(cfg, tmp_path / "b", progress=False)
    assert resumed["step"] == full["step"] == 8
    chex_equal = jax.tree_util.tree_map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)),
                                        full["state"].params, resumed["state"].params)
    assert all(jax.tree_util.tree_leaves(chex_equal))
    for a, b in zip(jax.tree_util.tree_leaves(full["state"].opt_state), jax.tree_util.tree_leaves(resumed["state"].opt_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_nan_stops_with_the_step_and_keeps_the_last_checkpoint(tiny_cfg, pretrained, tmp_path, monkeypatch):
    # fine-tuning: the check is the stages' shared Trainer's, and a distilled checkpoint is 1 % of a pretraining's
    from distillpose_jax.data import pipeline

    cfg = apply_overrides(tiny_cfg, ["aux.name=PA", "aux.homoscedastic=true", "run.log_every=1", "run.checkpoint_every=2",
                                     "run.eval_every=1000"])  # no mid-run validation batches
    original = pipeline.QuadSource.batch
    calls = {"n": 0}

    def poisoned(self, indices, epoch):
        b = original(self, indices, epoch)
        calls["n"] += 1
        if calls["n"] == 5:
            b["t"] = b["t"] * np.nan
        return b

    monkeypatch.setattr(pipeline.QuadSource, "batch", poisoned)
    with pytest.raises(TrainingDivergedError, match=r"by step 5: .*the last good checkpoint \(step 4\) is intact"):
        run_finetune(cfg, tmp_path / "nan", pretrained, progress=False)
    raw, meta = checkpoint.restore_raw(tmp_path / "nan")
    assert meta["step"] == 4
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(raw["params"]))


def test_workdir_refuses_another_stage_or_config(tiny_cfg, pretrained, tmp_path):
    wd = tmp_path / "pretrain"  # a copy: the session's pretraining is read by other tests at the same time
    shutil.copytree(pretrained, wd)
    # A workdir of another stage, or trained with another config, is refused.
    with pytest.raises(workdirs.WorkdirError, match="stage='pretrain'"):
        run_finetune(apply_overrides(tiny_cfg, ["aux.name=PA"]), wd, pretrained, progress=False)
    with pytest.raises(workdirs.WorkdirError, match=r"different config \(pretrain.lr: 0.001 -> 0.5\)"):
        run_pretrain(apply_overrides(tiny_cfg, ["pretrain.lr=0.5"]), wd, progress=False)
    # Settings pretraining never reads do not make its workdir incompatible.
    lines = (wd / "metrics.jsonl").read_text()
    out = run_pretrain(apply_overrides(tiny_cfg, ["camnet.medium_min_rotation_deg=7", "finetune.lr=0.3"]), wd,
                       progress=False)
    assert out["step"] == 24 and set(out["val"]) >= {"P1_t", "P4_r"}
    # the finished run started again logs nothing: no second validation line, no second events file
    assert (wd / "metrics.jsonl").read_text() == lines and len(list((wd / "tb").iterdir())) == 1


def test_cli_rejects_bad_combinations(tmp_path):
    env = dict(os.environ, DISTILLPOSE_CACHE=str(tmp_path))
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "train"), "--stage", "pretrain", "--aux", "PA"],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 2 and "error: --aux and --homoscedastic belong to --stage finetune" in r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "train"), "--stage", "finetune", "--aux", "QQ"],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 2 and "'PA', 'PF', 'EA', 'EF', 'ATL', 'FTL'" in r.stderr


def test_a_depth_free_scene_fine_tunes(pretrained, tiny_cfg, tiny_synthetic, tmp_path, capsys):
    """No depth at all: CamNet quadruplets and the validation pairs come from poses with the assumed depth,
    so fine-tuning (the stage that refused such a scene before) runs to its last step."""

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    for p in data.rglob("*.depth.png"):
        p.unlink()
    cfg = apply_overrides(tiny_cfg, [f"data.root={data}", "aux.name=PA", "aux.homoscedastic=true"])
    out = run_finetune(cfg, tmp_path / "ft", pretrained, progress=False)
    assert out["step"] == cfg.finetune.steps and np.isfinite(out["val"]["P1_t"])
    quads = [q for q in (tmp_path / "ft" / "camnet_quadruplets.txt").read_text().splitlines() if not q.startswith("#")]
    assert quads
    err = capsys.readouterr().err  # the depth assumed is derived from the poses and said so
    assert "no depth, pose-based overlaps with an assumed depth of " in err and "(where the cameras' optical axes meet" in err


def test_extra_scenes_join_training_only_and_a_changed_set_is_not_resumed(tiny_cfg, tiny_synthetic, tmp_path):
    from distillpose_jax.data import pairs
    from distillpose_jax.infra.errors import DatasetError

    extra_root = tmp_path / "extra"
    shutil.copytree(tiny_synthetic, extra_root)
    cfg = apply_overrides(tiny_cfg, [f"data.extra_roots={extra_root}", "pretrain.steps=2", "run.checkpoint_every=2"])
    wd = tmp_path / "pre"
    run_pretrain(cfg, wd, progress=False)
    extra = json.loads((wd / "run.json").read_text())["data"]["extra"]
    assert extra["roots"] == [str(extra_root)] and len(extra["fingerprint"]) == 16
    train = pairs.read_nnnet_pairs(wd / "nnnet_pairs.txt")
    val = pairs.read_nnnet_pairs(wd / "val_pairs.txt")
    assert {s for s in train.scenes if s.startswith("extra0-")} == {"extra0-synth00", "extra0-synth01"}
    assert {s for s in train.scenes if not s.startswith("extra")}  # the target's own pairs stay
    assert val.scenes and not [s for s in val.scenes if s.startswith("extra")]  # never validated on
    with pytest.raises(workdirs.WorkdirError, match=r"different config \(data.extra_roots: \["):
        run_pretrain(apply_overrides(cfg, ["data.extra_roots=", "pretrain.steps=4"]), wd, progress=False)
    pose = sorted(extra_root.rglob("frame-*.pose.txt"))[0]
    m = np.loadtxt(pose)
    m[0, 3] += 0.5
    np.savetxt(pose, m)  # the same roots, other poses: not the data it was trained beside
    with pytest.raises(workdirs.WorkdirError, match="was trained beside the extra scenes"):
        run_pretrain(apply_overrides(cfg, ["pretrain.steps=4"]), wd, progress=False)
    with pytest.raises(DatasetError, match=r"^/nonexistent: data.extra_roots names a dataset folder, and this is not one$"):
        run_pretrain(apply_overrides(cfg, ["data.extra_roots=/nonexistent"]), tmp_path / "other", progress=False)
    with pytest.raises(ConfigError, match="data.extra_roots names dataset folders other than data.root"):
        apply_overrides(cfg, [f"data.root={tiny_synthetic}", f"data.extra_roots={tiny_synthetic}"])
