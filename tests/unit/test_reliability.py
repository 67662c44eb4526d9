"""Hostile and careless inputs: one clear message per class, nothing on disk lost (issue: reliability)."""

import dataclasses
import json
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

from distillpose_jax.workdir import WorkdirError, WorkdirLock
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
    train, val = stages.workdir_pairs(cfg, wd, scenes, info, progress=False)
    record = json.loads((wd / "nnnet_pairs.txt.source.json").read_text())
    assert record["data"] == info["data"]["fingerprint"] and record["kind"] == "nnnet"
    assert json.loads((wd / "val_pairs.txt.source.json").read_text())["kind"] == "val"
    stamp = (wd / "nnnet_pairs.txt").stat().st_mtime_ns
    stages.workdir_pairs(cfg, wd, scenes, info, progress=False)  # same data and settings: reused as they are
    assert (wd / "nnnet_pairs.txt").stat().st_mtime_ns == stamp
    capsys.readouterr()
    one = {"synth00": scenes["synth00"]}  # other data: the lists must describe it
    other = {"data": {"fingerprint": data_fingerprint(one)}}
    train2, _ = stages.workdir_pairs(cfg, wd, one, other, progress=False)
    assert set(train2.scenes) == {"synth00"} and set(train.scenes) == {"synth00", "synth01"}
    assert "nnnet_pairs.txt was made from other data or settings; making it again" in capsys.readouterr().err
    assert json.loads((wd / "nnnet_pairs.txt.source.json").read_text())["data"] == other["data"]["fingerprint"]
    # a list without its record (killed between the two writes) is remade too
    (wd / "nnnet_pairs.txt.source.json").unlink()
    stages.workdir_pairs(cfg, wd, one, other, progress=False)
    assert "records no source; making it again" in capsys.readouterr().err


def test_optimizer_state_is_checksummed_for_resuming(tmp_path):
    """A checkpoint whose optimizer moments differ from what its meta records is skipped when resuming (one
    warning naming the step); inference, which reads only the weights, is unaffected."""
    import jax.numpy as jnp
    import optax

    from distillpose_jax import checkpoint
    from distillpose_jax.train.steps import TrainState

    tx = optax.adam(1e-3)
    state = TrainState.create(apply_fn=None, params={"w": jnp.ones(3)}, tx=tx, batch_stats={"m": jnp.zeros(2)})
    mgr = checkpoint.checkpoint_manager(tmp_path)
    checkpoint.save_checkpoint(mgr, 1, state, {"step": 1})
    moved = state.replace(opt_state=jax.tree_util.tree_map(lambda x: x + 1, state.opt_state))
    meta = {"step": 2, "checksum": checkpoint.tree_checksum(moved), "opt_checksum": checkpoint.tree_checksum(state, ("opt_state",))}
    mgr.save(2, args=checkpoint.ocp.args.Composite(state=checkpoint.ocp.args.StandardSave(moved), meta=checkpoint.ocp.args.JsonSave(meta)), force=True)
    mgr.wait_until_finished()
    warnings = []
    step, restored, _ = checkpoint.restore_intact(mgr, tmp_path, state, warn=warnings.append)
    assert step == 1 and len(warnings) == 1 and "checkpoint step 2 is damaged" in warnings[0]
    assert "optimizer-state checksum mismatch" in warnings[0]
    step, _, _ = checkpoint.restore_intact(mgr, tmp_path, None, warn=warnings.append)  # weights only: step 2 is fine
    assert step == 2
    mgr.close()


def test_one_scene_of_a_workdir_still_warns_when_the_data_changed(tiny_synthetic, tmp_path, capsys):
    """bin/build-db --scene S (scenes_for with one scene) compares the training's fingerprint over the same
    scenes as training read, so a changed pose anywhere is reported as for bin/evaluate."""
    import shutil

    from distillpose_jax.cli.common import scenes_for
    from distillpose_jax.config import load_config, to_dict

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(data)))
    wd = tmp_path / "wd"
    wd.mkdir()
    info = {"stage": "finetune", "config": to_dict(cfg), "data": {"root": str(data), "fingerprint": data_fingerprint(load_dataset(data))}}
    (wd / "run.json").write_text(json.dumps(info))
    scenes_for(str(wd), None, "synth00")
    assert "WARNING" not in capsys.readouterr().err
    pose = next((data / "synth01").rglob("*.pose.txt"))  # another scene than the one asked for
    m = np.loadtxt(pose)
    m[0, 3] += 0.5
    np.savetxt(pose, m)
    scenes_for(str(wd), None, "synth00")
    assert "WARNING: its frames or poses changed since training" in capsys.readouterr().err


def test_resuming_with_another_from_is_refused(tmp_path):
    import jax.numpy as jnp

    from distillpose_jax import checkpoint
    from distillpose_jax import workdir as workdirs
    from distillpose_jax.config import load_config, to_dict

    cfg = to_dict(load_config("tiny"))
    wd = tmp_path / "ft"
    workdirs.check_workdir(wd, {"stage": "finetune", "config": cfg, "source": str(tmp_path / "pre-a")})
    mgr = checkpoint.checkpoint_manager(wd)
    checkpoint.save_checkpoint(mgr, 1, {"params": {"w": jnp.ones(2)}, "batch_stats": {}}, {"step": 1})
    mgr.close()
    workdirs.check_workdir(wd, {"stage": "finetune", "config": cfg, "source": str(tmp_path / "pre-a")})  # same: resumes
    with pytest.raises(workdirs.WorkdirError, match=r"ft was fine-tuned from .*pre-a; this command names .*pre-b \(--from\); "
                                             "resume with the same --from or use another --workdir"):
        workdirs.check_workdir(wd, {"stage": "finetune", "config": cfg, "source": str(tmp_path / "pre-b")})
    assert json.loads((wd / "run.json").read_text())["source"].endswith("pre-a")  # the record is not rewritten


def test_a_damaged_run_json_does_not_hide_the_latest_pretraining(tmp_path, capsys):
    from distillpose_jax.workdir import WorkdirError, find_latest_pretrain

    (tmp_path / "good" / "checkpoints").mkdir(parents=True)
    (tmp_path / "good" / "run.json").write_text(json.dumps({"stage": "pretrain"}))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "run.json").write_text('{"stage": "pre')
    (tmp_path / "list").mkdir()
    (tmp_path / "list" / "run.json").write_text("[1]")
    assert find_latest_pretrain(tmp_path) == tmp_path / "good"
    err = capsys.readouterr().err
    assert "bad/run.json: unreadable (JSONDecodeError)" in err and "list/run.json: unreadable (AttributeError)" in err
    with pytest.raises(WorkdirError, match="no pretrain workdir under"):
        find_latest_pretrain(tmp_path / "bad")


def test_a_checkpoint_rotated_away_while_read_is_not_damage(tmp_path):
    """Reading a workdir that is still training (keep_checkpoints=1): the step listed first vanishes between the
    listing and the read; the reader lists again and takes the newer one, without a 'damaged' warning."""
    import jax.numpy as jnp

    from distillpose_jax import checkpoint

    mgr = checkpoint.checkpoint_manager(tmp_path)
    for step in (1, 2):
        checkpoint.save_checkpoint(mgr, step, {"params": {"w": jnp.full(2, step)}, "batch_stats": {}}, {"step": step})
    real_restore = mgr.restore
    calls = []

    def racing_restore(step, args=None):
        calls.append(step)
        if len(calls) == 1:  # the trainer saves step 3 and rotates step 2 away just now
            checkpoint.save_checkpoint(mgr_writer, 3, {"params": {"w": jnp.full(2, 3)}, "batch_stats": {}}, {"step": 3})
            shutil.rmtree(tmp_path / "checkpoints" / "2")
            raise FileNotFoundError(str(tmp_path / "checkpoints" / "2"))
        return real_restore(step, args=args)

    mgr_writer = checkpoint.checkpoint_manager(tmp_path)
    mgr.restore = racing_restore
    warnings = []
    step, state, _ = checkpoint.restore_intact(mgr, tmp_path, None, warn=warnings.append)
    assert warnings == [] and step == 3 and float(state["params"]["w"][0]) == 3
    mgr.close()
    mgr_writer.close()


def test_a_full_disk_inside_the_checkpoint_library_is_an_os_error_naming_the_step(tmp_path):
    import errno

    import jax.numpy as jnp

    from distillpose_jax import checkpoint

    mgr = checkpoint.checkpoint_manager(tmp_path)

    def full(*a, **k):
        raise ValueError("tensorstore: Error writing local file: [OS error: No space left on device]")

    mgr.save = full
    with pytest.raises(OSError) as e:
        checkpoint.save_checkpoint(mgr, 7, {"params": {"w": jnp.ones(2)}, "batch_stats": {}}, {"step": 7})
    assert e.value.errno == errno.ENOSPC and e.value.filename.endswith("checkpoints/7")
    mgr.close()


def test_two_builders_of_one_cold_image_cache_both_succeed(tiny_synthetic, tmp_path):
    """Two trainings start on a cold cache at once: each writes its own temporary and the rename publishes only a
    complete file, so both see every row (no FileNotFoundError, no half-written rows)."""
    import threading

    from distillpose_jax.data.pipeline import ImageStore

    scenes = load_dataset(tiny_synthetic)
    stores, errors = [], []

    def build():
        try:
            stores.append(ImageStore(scenes, 32, cache_dir=tmp_path, progress=False))
        except Exception as e:  # noqa: BLE001 - collected for the assertion
            errors.append(e)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(stores) == 2
    np.testing.assert_array_equal(np.asarray(stores[0].images), np.asarray(stores[1].images))
    assert np.asarray(stores[0].images).reshape(len(stores[0].keys), -1).max(1).min() > 0  # no black (unwritten) row
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_a_missing_optional_dependency_is_one_line_naming_its_extra(capsys):
    from distillpose_jax.cli.common import run

    def needs_pycolmap(argv):
        raise ModuleNotFoundError("No module named 'pycolmap'", name="pycolmap")

    with pytest.raises(SystemExit) as e:
        run(needs_pycolmap)
    assert e.value.code == 2
    assert capsys.readouterr().err == "error: pycolmap: not installed; this command needs it: pip install -e . (pycolmap is a dependency of the project)\n"

    def needs_other(argv):
        raise ModuleNotFoundError("No module named 'nothing_optional'", name="nothing_optional")

    with pytest.raises(ModuleNotFoundError):  # a missing required module is a real bug: its traceback stays
        run(needs_other)


def test_a_study_fits_its_batches_to_a_small_capture_or_refuses_it_before_pretraining(tiny_synthetic, capsys):
    from distillpose_jax.config import apply_overrides, load_config
    from distillpose_jax.study import fit_to_data

    scenes = load_dataset(tiny_synthetic)
    cfg = load_config("tiny")
    assert fit_to_data(tiny_synthetic, scenes, cfg)[0] == cfg  # enough: nothing changes
    big = apply_overrides(cfg, ["finetune.batch_size=1000"])  # more than the capture's quadruplets: shrunk, said so
    fitted = fit_to_data(tiny_synthetic, scenes, big)[0]
    assert 4 <= fitted.finetune.batch_size < 1000
    assert (f"note: finetune.batch_size 1000 -> {fitted.finetune.batch_size}: the capture has only "
            f"{fitted.finetune.batch_size} CamNet quadruplets (--set finetune.batch_size=N overrides)") in capsys.readouterr().err
    strict = apply_overrides(cfg, ["camnet.hard_max_overlap=0.02", "camnet.adapt=false"])  # no hard partner anywhere
    with pytest.raises(ConfigError) as e:
        fit_to_data(tiny_synthetic, scenes, strict)
    frames = sum(len(sc.train) for sc in scenes.values())
    assert str(e.value) == (f"{tiny_synthetic}: CamNet quadruplets mining finds 0 in {frames} training frames, fewer than "
                            "the smallest batch of 4: this capture is too small to train; relax the thresholds printed "
                            "above or add frames")


@pytest.mark.parametrize("argv, message", [
    ([], "nothing to evaluate: give --finetune WORKDIR ..., --pretrain WORKDIR and/or --ensemble WORKDIR ..."),
    (["--finetune", "w", "--layer", "abc"], "--layer must be comma-separated heads among 1, 2, 3, 4, got 'abc'"),
    (["--finetune", "w", "--layer", "5"], "--layer must be comma-separated heads among 1, 2, 3, 4, got '5'"),
    (["--finetune", "w", "--batch-size", "0"], "--batch-size must be >= 1, got 0"),
])
def test_bin_evaluate_flags_are_checked_before_any_work(argv, message):
    from distillpose_jax.cli import evaluate as evaluate_cli

    with pytest.raises(ConfigError) as e:
        evaluate_cli.main(argv)
    assert str(e.value) == message


def test_bin_evaluate_plots_naming_a_file_is_refused_up_front(tmp_path):
    from distillpose_jax.cli import evaluate as evaluate_cli

    (tmp_path / "plots").write_text("a file")
    with pytest.raises(ConfigError) as e:
        evaluate_cli.main(["--finetune", "w", "--plots", str(tmp_path / "plots")])
    assert str(e.value) == f"{tmp_path / 'plots'}: --plots names a folder to write into, and this is a file"


def test_a_checkpoint_save_over_the_file_size_limit_leaves_only_the_previous_checkpoints(tmp_path):
    """A real EFBIG (RLIMIT_FSIZE in a child process) while saving step 2 after step 1: OSError EFBIG naming the
    step, and no ``2.orbax-checkpoint-tmp`` left beside step 1; a partial folder left by a killed run is removed
    by the next writer's manager."""
    import errno
    import subprocess
    import sys

    child = """
import os, resource, sys
from pathlib import Path
import numpy as np
import jax.numpy as jnp
from distillpose_jax import checkpoint
wd = Path(sys.argv[1])
mgr = checkpoint.checkpoint_manager(wd)
checkpoint.save_checkpoint(mgr, 1, {"params": {"w": jnp.ones(2)}, "batch_stats": {}}, {"step": 1})
resource.setrlimit(resource.RLIMIT_FSIZE, (256 * 1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
big = jnp.asarray(np.random.default_rng(0).random(1 << 20, dtype=np.float32))  # 4 MB that do not compress
try:
    checkpoint.save_checkpoint(mgr, 2, {"params": {"w": big}, "batch_stats": {}}, {"step": 2})
except OSError as e:
    print("OSError", e.errno, e.filename)
print(sorted(os.listdir(wd / "checkpoints")))
"""
    r = subprocess.run([sys.executable, "-c", child, str(tmp_path)], capture_output=True, text=True, timeout=300)
    lines = r.stdout.strip().splitlines()
    assert r.returncode == 0 and lines[-2:] == [f"OSError {errno.EFBIG} {tmp_path.resolve() / 'checkpoints' / '2'}",
                                                "['1']"], (r.stdout, r.stderr[-2000:])
    from distillpose_jax import checkpoint

    (tmp_path / "checkpoints" / "3.orbax-checkpoint-tmp").mkdir()  # as a SIGKILL mid-save leaves it
    checkpoint.checkpoint_manager(tmp_path, read_only=True).close()  # a reader leaves it
    assert (tmp_path / "checkpoints" / "3.orbax-checkpoint-tmp").is_dir()
    checkpoint.checkpoint_manager(tmp_path).close()  # the next writer removes it
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["1"]


def test_a_note_is_printed_once_per_process(capsys):
    from distillpose_jax.infra.errors import note

    for _ in range(3):
        note("note: room: thresholds adapted")
    note("note: hall: thresholds adapted")
    assert capsys.readouterr().err == "note: room: thresholds adapted\nnote: hall: thresholds adapted\n"


def test_orbax_writer_thread_tracebacks_of_a_full_disk_are_not_logged(caplog):
    """Orbax's writer threads log a disk error with its traceback before save_checkpoint raises it as one line:
    those records are dropped; any other thread error is still logged."""
    import logging

    from distillpose_jax import checkpoint  # noqa: F401 (installs the absl filter)

    absl = logging.getLogger("absl")
    with caplog.at_level(logging.ERROR):
        absl.error("[thread=array_type_handler] _SignalingThread.run() raised an exception: OUT_OF_RANGE: Failed to "
                   "write 135061504 bytes to file 22: File too large [os_error_code='27']")
        absl.error("[thread=array_type_handler] _SignalingThread.run() raised an exception: INTERNAL: bad shard")
    assert [r.getMessage().rsplit(": ", 1)[-1] for r in caplog.records] == ["bad shard"]


def test_the_early_sigterm_handler_is_installed_when_the_commands_import():
    """``import distillpose_jax.cli`` (the first line of every command) records a SIGTERM from then on, although
    importing ``multiprocessing`` makes ``__mp_main__`` a name of ``__main__`` (the check once read it as a spawned
    worker and never installed the handler); a spawned worker is still left with the default."""
    import subprocess
    import sys

    child = """
import multiprocessing, signal
import distillpose_jax.cli as c

def handler(_):
    return signal.getsignal(signal.SIGTERM) is signal.SIG_DFL, c.in_worker()

if __name__ == "__main__":
    print(signal.getsignal(signal.SIGTERM).__name__, c.in_worker())
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        print(pool.map(handler, [0]))
"""
    script = Path(tempfile.mkdtemp()) / "early.py"
    script.write_text(child)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert r.stdout.split("\n")[:2] == ["_early_sigterm False", "[(True, True)]"], (r.stdout, r.stderr[-2000:])


def test_a_folder_output_never_replaces_what_its_command_did_not_write(tmp_path):
    """``whole_folder`` refuses an output folder holding the user's files, the input itself, a folder inside it
    or holding it; replaces its own previous output; follows a symbolic link (the target replaced, the link kept);
    an error inside names the output, not the folder it was built in."""
    import errno

    from distillpose_jax.cli.common import whole_folder

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ConfigError, match=r"mine: exists and holds files bin/export did not write; give a new or empty "
                                          r"folder \(nothing was changed\)$"):
        with whole_folder(mine, "export"):
            pass
    assert (mine / "notes.txt").read_text() == "keep"
    for out, word in ((mine, "be"), (mine / "sub", "lie inside"), (tmp_path, "hold")):
        with pytest.raises(ConfigError, match=rf"the output folder would {word} the input {mine.resolve()}; give a folder "
                                              r"of its own$"):
            with whole_folder(out, "export", [mine]):
                pass
    out = tmp_path / "out"
    for k in range(2):  # the second run replaces the first's output
        with whole_folder(out, "export") as partial:
            (partial / "f.txt").write_text(str(k))
    assert (out / "f.txt").read_text() == "1"
    link = tmp_path / "link"
    link.symlink_to(out)
    with whole_folder(link, "export") as partial:
        (partial / "f.txt").write_text("via link")
    assert link.is_symlink() and (out / "f.txt").read_text() == "via link"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "mine", "out"]
    with pytest.raises(OSError) as e:
        with whole_folder(out, "export") as partial:
            raise OSError(errno.EFBIG, "File too large", str(partial / "sub" / "x.png"))
    assert e.value.filename == str(out / "sub" / "x.png") and (out / "f.txt").read_text() == "via link"


def test_an_image_cut_short_by_a_file_size_limit_is_an_error_not_a_success(tmp_path):
    """``atomic.imwrite`` under RLIMIT_FSIZE (a child process): OSError EFBIG naming the image, no file left;
    cv2.imwrite itself returned True with a truncated PNG there."""
    import errno
    import subprocess
    import sys

    child = """
import resource, sys
import numpy as np
from distillpose_jax.infra import atomic
resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
noise = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)  # about 900 KB as PNG
try:
    atomic.imwrite(sys.argv[1], noise)
except OSError as e:
    print("OSError", e.errno, e.filename)
"""
    r = subprocess.run([sys.executable, "-c", child, str(tmp_path / "a.png")], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == f"OSError {errno.EFBIG} {tmp_path / 'a.png'}", (r.stdout, r.stderr[-2000:])
    assert list(tmp_path.iterdir()) == []


def test_an_evaluation_report_is_all_or_nothing(tmp_path, monkeypatch):
    """The JSON and the plots of ``bin/evaluate --json F --plots DIR``: a failure while plotting leaves the previous
    JSON and plots as they were (the JSON is committed with the plots' folder, not before it); a folder of the user's
    is refused; a folder of only the report's own PNGs (one written before the mark) is replaced."""
    import errno

    from distillpose_jax.eval import report

    plots, js = tmp_path / "plots", tmp_path / "eval.json"
    plots.mkdir()
    (plots / "error_cdf.png").write_bytes(b"old")
    js.write_text("old")

    def full(*a, **k):
        raise OSError(errno.EFBIG, "File too large", str(a[-1]))

    monkeypatch.setattr(report, "plot_cdfs", full)
    monkeypatch.setattr(report, "markdown_tables", lambda *a, **k: "")
    with pytest.raises(OSError):
        report.write_report([], {}, "root", str(js), str(plots))
    assert js.read_text() == "old" and sorted(p.name for p in plots.iterdir()) == ["error_cdf.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json", "plots"]
    for name in ("head_scatter", "rejection"):
        monkeypatch.setattr(report, f"plot_{name}", lambda rows, path: path.write_bytes(b"new"))
    monkeypatch.setattr(report, "plot_cdfs", lambda rows, path, units: path.write_bytes(b"new"))
    monkeypatch.setattr(report, "plot_trajectories", lambda rows, scenes, d: None)
    monkeypatch.setattr(report, "trajectory_rows", lambda rows: rows)
    report.write_report([object()], {}, "root", None, str(plots))  # a folder of its PNGs: replaced
    assert (plots / "error_cdf.png").read_bytes() == b"new" and (plots / ".distillpose-output").is_file()
    (tmp_path / "own").mkdir()
    (tmp_path / "own" / "thesis.tex").write_text("mine")
    with pytest.raises(ConfigError, match=r"own: exists and holds files bin/evaluate --plots did not write"):
        report.write_report([], {}, "root", None, str(tmp_path / "own"))


@pytest.mark.parametrize("setting, message", [("model.head_hidden=0", "model.head_hidden must be an integer in [1, 65536], got 0"),
                                              ("model.aux_hidden=-3", "model.aux_hidden must be an integer in [1, 65536], got -3")])
def test_a_head_of_no_width_is_refused(setting, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(load_config(), [setting])
    assert str(e.value) == message


def test_a_stop_swallowed_in_a_garbage_collection_callback_still_ends_the_command_before_it_writes(tmp_path, capsys):
    """A SIGTERM whose KeyboardInterrupt lands in a ``__del__`` (Python only prints it there) once let the command
    write everything and exit 130 after: the request is recorded, the next write is refused as the interrupt, the
    previous file stays whole, nothing is printed as 'Exception ignored', and the command exits 130; a stopped
    training's last checkpoint is still let through (``interrupt.final_writes``)."""
    import gc
    import os
    import signal

    from distillpose_jax.infra import atomic, interrupt
    from distillpose_jax.cli.common import run

    out = tmp_path / "out.txt"
    out.write_text("previous")

    class SignalledInCollection:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler's raise happens here, where Python swallows it

    def main(argv):
        SignalledInCollection()
        gc.collect()
        atomic.write_text(out, "new")  # the command goes on, unaware

    with pytest.raises(SystemExit) as e:
        run(main, [])
    assert e.value.code == 130 and out.read_text() == "previous" and list(tmp_path.iterdir()) == [out]
    err = capsys.readouterr().err
    assert "Exception ignored" not in err and err.strip().endswith("interrupted")
    assert interrupt.stop_requested()
    with interrupt.final_writes():
        atomic.write_text(out, "checkpoint")
    assert out.read_text() == "checkpoint"


@pytest.mark.parametrize("command, argv, flag", [
    ("import_scene", ["--from", "tum", "SRC", "--out", "afile/x"], "--out"),
    ("localize", ["--db", "db.npz", "--pose-dir", "afile/x", "q.png"], "--pose-dir"),
    ("pairs", ["--kind", "nnnet", "--out", "afile/x"], "--out"),
    ("reproduce", ["--dry-run", "--out", "afile/x"], "--out"),
    ("train", ["--stage", "pretrain", "--workdir", "afile/x"], "--workdir"),
    ("evaluate", ["--finetune", "wd", "--plots", "afile/x"], "--plots"),
])
def test_an_output_under_a_file_is_refused_before_any_work(tmp_path, monkeypatch, command, argv, flag):
    import importlib

    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError) as e:
        importlib.import_module(f"distillpose_jax.cli.{command}").main(argv)
    assert str(e.value) == f"afile: {flag}'s folder is a file"


def test_a_path_error_deep_in_a_command_is_one_line(capsys):
    """Where a folder on an output's path is a file (or a folder stands where a file goes) past the up-front checks:
    one line and exit 2, not a traceback."""
    import errno

    from distillpose_jax.cli.common import run

    def main(argv):
        raise NotADirectoryError(errno.ENOTDIR, "Not a directory", "afile/x")

    with pytest.raises(SystemExit) as e:
        run(main, [])
    assert e.value.code == 2
    assert capsys.readouterr().err == "error: afile/x: Not a directory (a folder on its path is a file; the previous file is unchanged)\n"


def test_a_file_output_that_is_a_symbolic_link_is_written_through(tmp_path):
    """The file a link names is replaced and the link kept (it was replaced by a plain file, the target left stale)."""
    from distillpose_jax.infra import atomic

    target = tmp_path / "real" / "poses.json"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "poses.json"
    link.symlink_to(target)
    atomic.write_text(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.json", "real"] and list(target.parent.iterdir()) == [target]


def test_onnx_localize_names_a_missing_export_file(tmp_path):
    pytest.importorskip("onnxruntime")
    from distillpose_jax.deploy.onnx_localize import OnnxLocalizer

    for name in ("model.json", "encoder.onnx", "head.onnx"):
        (tmp_path / name).write_text("{}")
    with pytest.raises(ValueError) as e:
        OnnxLocalizer(tmp_path, tmp_path / "db.npz", "encoder.int8.onnx")
    assert str(e.value) == f"{tmp_path / 'encoder.int8.onnx'}: not found (bin/export --int8 writes it)"


def test_bin_evaluate_never_writes_over_a_workdirs_own_files(tmp_path):
    from distillpose_jax.cli import evaluate

    (tmp_path / "wd").mkdir()
    (tmp_path / "wd" / "run.json").write_text("{}")
    with pytest.raises(ConfigError) as e:
        evaluate.main(["--finetune", str(tmp_path / "wd"), "--json", str(tmp_path / "wd" / "run.json")])
    assert str(e.value) == f"{tmp_path / 'wd' / 'run.json'}: --json names one of the command's inputs; give a file of its own"
    assert (tmp_path / "wd" / "run.json").read_text() == "{}"
