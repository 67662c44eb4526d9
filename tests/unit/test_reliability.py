"""Hostile and careless inputs: one clear message per class, nothing on disk lost (issue: reliability)."""

import json

import pytest

from distillpose_jax.checkpoint import WorkdirError, WorkdirLock
from distillpose_jax.config import ConfigError, apply_overrides, load_config
from distillpose_jax.data import DatasetError, load_dataset
from distillpose_jax.data.sevenscenes import data_fingerprint


@pytest.mark.parametrize("setting, message", [
    ("run.keep_checkpoints=0", "run.keep_checkpoints must be >= 1, got 0 (0 would delete every checkpoint)"),
    ("run.keep_checkpoints=-2", "run.keep_checkpoints must be >= 1, got -2 (0 would delete every checkpoint)"),
    ("run.checkpoint_every=0", "run.checkpoint_every must be >= 1, got 0"),
    ("run.log_every=0", "run.log_every must be >= 1, got 0"),
    ("run.eval_pairs=0", "run.eval_pairs must be >= 1, got 0"),
    ("run.seed=-1", "run.eval_every and run.seed must be >= 0, got 0 and -1"),
    ("pretrain.lr=nan", "pretrain.lr must be a finite number > 0, got nan"),
    ("finetune.lr=0", "finetune.lr must be a finite number > 0, got 0.0"),
    ("finetune.steps=0", "finetune.batch_size and finetune.steps must be >= 1, got 16 and 0"),
    ("loss.beta=inf", "loss.beta must be finite, got inf"),
])
def test_bad_run_settings_are_refused_with_one_line(setting, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(load_config(), [setting])
    assert str(e.value) == message


def test_scene_folder_without_split_is_an_error_not_skipped(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name / "seq-01").mkdir(parents=True)
    (tmp_path / "a" / "TrainSplit.txt").write_text("sequence1\n")
    (tmp_path / "a" / "TestSplit.txt").write_text("")
    with pytest.raises(DatasetError, match=r"b: has sequence folders but no TrainSplit.txt"):
        load_dataset(tmp_path)


def test_workdir_lock_is_exclusive_and_released(tmp_path):
    with WorkdirLock(tmp_path / "wd"):
        with pytest.raises(WorkdirError, match=r"another run \(pid \d+\) is training in this workdir"):
            with WorkdirLock(tmp_path / "wd"):
                pass
    with WorkdirLock(tmp_path / "wd"):  # released on exit
        pass


def test_data_fingerprint_sees_poses_and_frames(tiny_synthetic):
    scenes = load_dataset(tiny_synthetic)
    fp = data_fingerprint(scenes)
    assert fp == data_fingerprint(load_dataset(tiny_synthetic))
    f = scenes["synth00"].train[0]
    moved = f.pose.copy()
    moved[0, 3] += 0.01
    object.__setattr__(f, "pose", moved)
    assert data_fingerprint(scenes) != fp
    assert data_fingerprint({"synth00": scenes["synth00"]}) != data_fingerprint(load_dataset(tiny_synthetic))


def test_derived_lists_record_their_source_and_are_remade_for_other_data(tiny_synthetic, tmp_path, capsys):
    """A first run that died after writing its pair lists, then a corrected command on other data: the lists
    are made again from the new data (with a note), never silently reused; the same data reuses them."""
    from distillpose_jax.config import load_config
    from distillpose_jax.train import stages

    cfg = load_config("tiny")
    scenes = load_dataset(tiny_synthetic)
    info = {"data": {"fingerprint": data_fingerprint(scenes)}}
    wd = tmp_path / "wd"
    wd.mkdir()
    train, val = stages._pairs(cfg, wd, scenes, info, progress=False)
    record = json.loads((wd / "nnnet_pairs.txt.source.json").read_text())
    assert record["data"] == info["data"]["fingerprint"] and record["kind"] == "nnnet"
    assert json.loads((wd / "val_pairs.txt.source.json").read_text())["kind"] == "val"
    stamp = (wd / "nnnet_pairs.txt").stat().st_mtime_ns
    stages._pairs(cfg, wd, scenes, info, progress=False)  # same data and settings: reused as they are
    assert (wd / "nnnet_pairs.txt").stat().st_mtime_ns == stamp
    capsys.readouterr()
    one = {"synth00": scenes["synth00"]}  # other data: the lists must describe it
    other = {"data": {"fingerprint": data_fingerprint(one)}}
    train2, _ = stages._pairs(cfg, wd, one, other, progress=False)
    assert set(train2.scenes) == {"synth00"} and set(train.scenes) == {"synth00", "synth01"}
    assert "nnnet_pairs.txt was made from other data or settings; making it again" in capsys.readouterr().err
    assert json.loads((wd / "nnnet_pairs.txt.source.json").read_text())["data"] == other["data"]["fingerprint"]
    # a list without its record (killed between the two writes) is remade too
    (wd / "nnnet_pairs.txt.source.json").unlink()
    stages._pairs(cfg, wd, one, other, progress=False)
    assert "records no source; making it again" in capsys.readouterr().err
