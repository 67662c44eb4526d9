"""A hostile or careless user: each bad input class gets one line `error: ...`, exit status 2, nothing lost."""

import json
import re
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from distillpose_jax import build_database, load_model
from distillpose_jax.checkpoint import restore_raw
from distillpose_jax.config import apply_overrides
from distillpose_jax.inference import LocalizeError
from distillpose_jax.train import run_finetune, run_pretrain

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def cli(args, cwd, env_cache=None, **kw):
    env = dict(os.environ)
    if env_cache:
        env["DISTILLPOSE_CACHE"] = str(env_cache)
    return subprocess.run([sys.executable, str(ROOT / "bin" / args[0]), *args[1:]], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600, **kw)


def sigterm_caught(pid: int) -> bool:
    """Whether process ``pid`` has a SIGTERM handler (Linux: the SigCgt mask of /proc/PID/status)."""
    try:
        caught = next(line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(int(caught.split()[1], 16) >> (signal.SIGTERM - 1) & 1)


def one_error_line(r, expected: str):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    errors = [line for line in r.stderr.splitlines() if line.startswith("error: ")]
    assert errors == [f"error: {expected}"], r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def test_bad_settings_and_files_for_train(tmp_path, tiny_cfg):
    r = cli(["train", "--stage", "pretrain", "--config", "tiny", "--set", "run.keep_checkpoints=0"], tmp_path)
    one_error_line(r, "run.keep_checkpoints must be >= 1, got 0 (0 would delete every checkpoint)")
    r = cli(["train", "--stage", "pretrain", "--config", "tiny", "--set", "pretrain.lr=nan"], tmp_path)
    one_error_line(r, "pretrain.lr must be a finite number > 0, got nan")
    (tmp_path / "wd").mkdir()
    (tmp_path / "wd" / "run.json").write_text('{"stage": "pretr')  # truncated record
    r = cli(["evaluate", "--pretrain", "wd"], tmp_path)
    one_error_line(r, "wd/run.json: unreadable (JSONDecodeError: Unterminated string starting at: line 1 column 11 "
                      "(char 10)); the workdir's record is damaged")
    r = cli(["evaluate", "--pretrain", "missing"], tmp_path)
    one_error_line(r, "missing: not a training workdir (no run.json)")


def test_bad_databases_and_queries(finetuned, pretrained, tmp_path):
    model = load_model(finetuned)
    np.save(tmp_path / "x.npy", np.zeros(3))
    (tmp_path / "trunc.npz").write_bytes(b"PK\x03\x04garbage")
    for name, msg in (("x.npy", "not a distillpose database (ValueError: a single array (.npy), not an .npz archive)"),
                      ("trunc.npz", "not a distillpose database (BadZipFile: File is not a zip file)")):
        with pytest.raises(LocalizeError) as e:
            from distillpose_jax import Database

            Database.load(tmp_path / name, model)
        assert str(e.value) == f"{tmp_path / name}: {msg}"
    rng = np.random.default_rng(0)
    db = build_database(model, rng.integers(0, 256, (4, 32, 32, 3)).astype(np.uint8),
                        poses=(np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1))), progress=False, batch_size=4)
    db.q[2] = 0.0
    db.save(tmp_path / "zeroq.npz")
    from distillpose_jax import Database

    with pytest.raises(LocalizeError, match=r"quaternion of entry 2 \(2\) has norm 0, not 1"):
        Database.load(tmp_path / "zeroq.npz", model)
    from distillpose_jax import localize

    db.q[2] = [1.0, 0, 0, 0]
    with pytest.raises(LocalizeError, match=r"no pixels"):
        localize(np.zeros((0, 0, 3), np.uint8), db)
    with pytest.raises(LocalizeError, match=r"values in \[0, 1\] looks like scaled RGB"):
        localize(rng.uniform(0, 1, (32, 32, 3)).astype(np.float32), db)
    with pytest.raises(LocalizeError, match="layer must be 1, 2, 3 or 4, got 7"):
        load_model(pretrained, 7)
    r = cli(["export", "--workdir", str(pretrained), "--out", str(tmp_path / "onnx")], tmp_path)
    one_error_line(r, f"{pretrained}: export takes a distilled or fine-tuned workdir (stage 1 + P1), this is a "
                      "layerwise one (L1 (PL))")


def test_localize_keeps_good_images_and_refuses_colliding_pose_files(finetuned, tmp_path, tiny_cfg):
    from distillpose_jax.workdir import read_run
    from distillpose_jax.data.resolve import load_scenes

    _, cfg = read_run(finetuned)
    scene = load_scenes(cfg.data)[1]["synth00"]
    db = build_database(load_model(finetuned), scene.train, progress=False, batch_size=8)
    db.save(tmp_path / "db.npz")
    good = [str(f.color_path) for f in scene.test[:2]]
    (tmp_path / "bad.color.png").write_bytes(b"not a png")
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--json", "out.json", good[0],
             "bad.color.png", good[1]], tmp_path)
    assert r.returncode == 2 and "error: 1 of 3 images could not be localized (see above); the others' poses were written" in r.stderr
    out = json.loads((tmp_path / "out.json").read_text())
    assert [("error" in o) for o in out] == [False, True, False] and out[0]["image"] == good[0]
    assert 0.0 <= out[0]["confidence"] <= 1.0 and "confidence" in r.stdout
    for flag, value, message in (("--head-step", "2", "--head-step must be in [0, 1], got 2.0"),
                                 ("--gate", "-1", "--gate must be in [0, 1] (a confidence), got -1.0"),
                                 ("--top-k", "0", "--top-k must be an integer >= 1, got 0")):
        r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", flag, value, good[0]], tmp_path)
        one_error_line(r, message)
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--head-step", "0", "--json", "zero.json", good[0]], tmp_path)
    zero = json.loads((tmp_path / "zero.json").read_text())[0]  # no head step: the neighbour's own pose
    np.testing.assert_allclose(zero["t"], db.t[zero["neighbour_index"]], atol=1e-5)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        shutil.copy(good[0], tmp_path / d / "frame.color.png")
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--pose-dir", "poses", "a/frame.color.png",
             "b/frame.color.png"], tmp_path)
    one_error_line(r, "a/frame.color.png and b/frame.color.png would both write frame.pose.txt in --pose-dir; "
                      "localize them in separate runs (or with separate --pose-dir)")
    assert not (tmp_path / "poses").exists()
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--json", "a", good[0]], tmp_path)
    one_error_line(r, "a: --json names a folder; give a file name")
    # an ensemble of the same model twice: that model's pose, both neighbours listed
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--workdir", str(finetuned), "--db", "db.npz",
             "--json", "ens.json", good[0]], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    ens = json.loads((tmp_path / "ens.json").read_text())[0]
    np.testing.assert_allclose(ens["t"], out[0]["t"], atol=1e-5)
    assert ens["neighbour"] == [out[0]["neighbour"]] * 2 and ens["neighbour_index"] == [out[0]["neighbour_index"]] * 2
    r = cli(["localize", "--workdir", str(finetuned), "--db", "db.npz", "--workdir", str(finetuned), good[0]], tmp_path)
    one_error_line(r, "2 --workdir but 1 --db: give one database per workdir, in the same order")


# The loop's mechanics (checkpoints, resume, stop requests, a removed workdir) are the stages' shared Trainer;
# the tests below fine-tune from the session's pretraining, whose distilled state (the stem and stage 1) is a
# small part of a pretraining's (all four stages and their Adam moments). Pretraining's own resume is
# tests/integration/test_train.py::test_resume_equals_uninterrupted.
FINETUNE = ["aux.name=PA", "aux.homoscedastic=true"]  # the session fixture's variant: its programs are cached


def test_damaged_latest_checkpoint_falls_back_with_a_warning(tiny_cfg, pretrained, tmp_path):
    overrides = [*FINETUNE, "finetune.steps=12", "run.checkpoint_every=4", "run.keep_checkpoints=3", "run.eval_every=6"]
    cfg = apply_overrides(tiny_cfg, overrides)
    run_finetune(cfg, tmp_path / "wd", pretrained, progress=False)
    steps = sorted(int(p.name) for p in (tmp_path / "wd" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [4, 8, 12]
    for f in (tmp_path / "wd" / "checkpoints" / "12" / "state").rglob("*"):  # a bit flip in every data file
        if f.is_file() and "d" in f.parent.name:
            b = bytearray(f.read_bytes())
            b[len(b) // 2] ^= 0x01
            f.write_bytes(bytes(b))
    shutil.rmtree(tmp_path / "wd" / "checkpoints" / "8" / "state")  # and the one before deleted
    r = cli(["train", "--stage", "finetune", "--from", str(pretrained), "--config", "tiny", "--workdir", "wd", "--quiet",
             *(a for o in overrides for a in ("--set", o))], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2 and "checkpoint step 12 is damaged" in warnings[0] and "step 8" in warnings[1]
    assert "resuming" not in r.stderr or "from step 4" in r.stderr
    raw, meta = restore_raw(tmp_path / "wd")
    assert meta["step"] == 12 and all(np.all(np.isfinite(x)) for x in __import__("jax").tree_util.tree_leaves(raw["params"]))


def test_sigterm_checkpoints_and_a_second_run_is_locked_out(tiny_cfg, pretrained, tmp_path):
    args = [sys.executable, str(ROOT / "bin" / "train"), "--stage", "finetune", "--from", str(pretrained), "--config", "tiny",
            "--workdir", "wd", "--quiet", "--set", "finetune.steps=100000", "--set", "run.checkpoint_every=100000",
            *(a for o in FINETUNE for a in ("--set", o))]
    p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (tmp_path / "wd" / "metrics.jsonl").is_file():
            time.sleep(1)
        second = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2 and "another run (pid" in second.stderr and "is training in this workdir" in second.stderr
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=300)
    finally:
        p.kill()
    assert p.returncode == 130 and "interrupted" in err, err[-3000:]
    steps = [int(d.name) for d in (tmp_path / "wd" / "checkpoints").iterdir() if d.name.isdigit()]
    assert steps and max(steps) > 0  # the interrupted step was checkpointed although checkpoint_every is huge


def test_a_swallowed_sigterm_still_stops_training_with_a_checkpoint(tiny_cfg, pretrained, tmp_path, monkeypatch):
    """The stop request outlives a KeyboardInterrupt lost in an ignored callback: the loop raises it itself, and the
    stopped run's checkpoint is written although writes are refused after a stop (``interrupt.final_writes``)."""
    from distillpose_jax.infra import interrupt
    from distillpose_jax.train import trainer

    real = trainer._jitted

    def jitted(fn, *args, step=False, **kwargs):
        f = real(fn, *args, step=step, **kwargs)
        if not step:
            return f

        def swallowed(*a, **k):
            out = f(*a, **k)
            interrupt.request_stop()  # as the SIGTERM handler does, without its raise reaching the loop
            return out

        return swallowed

    monkeypatch.setattr(trainer, "_jitted", jitted)
    assert interrupted_finetune_steps(tiny_cfg, pretrained, tmp_path) == [1]  # stopped after step 1, checkpointed


def interrupted_finetune_steps(tiny_cfg, pretrained, tmp_path) -> list[int]:
    """A long fine-tuning run that must end by ``KeyboardInterrupt``; the steps it checkpointed. The stop request
    is cleared whatever happens, so that no later test inherits it."""
    from distillpose_jax.infra import interrupt

    try:
        with pytest.raises(KeyboardInterrupt):
            run_finetune(apply_overrides(tiny_cfg, [*FINETUNE, "finetune.steps=100000"]), tmp_path / "wd", pretrained,
                         progress=False)
    finally:
        interrupt.clear()
    return [int(d.name) for d in (tmp_path / "wd" / "checkpoints").iterdir() if d.name.isdigit()]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_inside_a_step_is_raised_after_it_with_the_new_state(tiny_cfg, pretrained, tmp_path, monkeypatch,
                                                                          signum):
    """Fault injection: the handler of SIGTERM and Ctrl-C runs just after the jitted step returned, before the loop
    holds its result. The step has donated the old state's buffers, so a raise there left the loop nothing to
    checkpoint ("Array has been deleted", exit 1; seen once under load). Inside the step it only records; the loop
    raises after the step, and the checkpoint holds the state after step 1. The command line installs it for
    both signals, and puts back the previous handlers after the command."""
    from distillpose_jax.infra import interrupt
    from distillpose_jax.cli import common
    from distillpose_jax.train import trainer

    real = trainer._jitted

    def jitted(fn, *args, step=False, **kwargs):
        f = real(fn, *args, step=step, **kwargs)
        if not step:
            return f

        def landed(state, batch):
            out = f(state, batch)
            signal.getsignal(signum)(signum, None)  # the signal arrives here, to the handler the command line installed
            return out
        return landed

    monkeypatch.setattr(trainer, "_jitted", jitted)
    before = signal.getsignal(signum)
    steps = []
    common.run(lambda argv: steps.extend(interrupted_finetune_steps(tiny_cfg, pretrained, tmp_path)))
    assert steps == [1] and signal.getsignal(signum) is before
    assert not interrupt.deferring()
    with pytest.raises(KeyboardInterrupt):  # outside a step the handler raises at once, as before
        common._stop(signum, None)
    interrupt.clear()


def test_resume_on_changed_data_is_refused(tiny_cfg, tmp_path, tiny_synthetic):
    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    cfg = apply_overrides(tiny_cfg, ["pretrain.steps=2", f"data.root={data}", "nnnet.candidates=15"])
    run_pretrain(cfg, tmp_path / "wd", progress=False)
    run = json.loads((tmp_path / "wd" / "run.json").read_text())
    assert run["config"]["data"]["root"] == str(data) and len(run["data"]["fingerprint"]) == 16
    pose = next(data.glob("synth00/seq-01/*.pose.txt"))
    m = np.loadtxt(pose)
    m[0, 3] += 0.5
    np.savetxt(pose, m)
    from distillpose_jax.workdir import WorkdirError

    with pytest.raises(WorkdirError, match=r"was trained on .* \(data fingerprint [0-9a-f]+\); .* has fingerprint"):
        run_pretrain(cfg, tmp_path / "wd", progress=False)


def test_a_file_size_limit_keeps_the_previous_database_and_names_it(finetuned, tmp_path):
    """A real EFBIG (RLIMIT_FSIZE) while bin/build-db replaces a good database: one line naming the file, exit 2,
    the previous database intact and loadable, no temporary left."""
    r = cli(["build-db", "--workdir", str(finetuned), "--scene", "synth00", "--out", "db.npz"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    good = (tmp_path / "db.npz").read_bytes()
    kib = max(1, len(good) // 2048)  # files larger than half the database cannot be written (bash's ulimit -f: KiB)
    r = subprocess.run(["bash", "-c", f'ulimit -f {kib}; exec "$0" "$@"', sys.executable, str(ROOT / "bin" / "build-db"),
                        "--workdir", str(finetuned), "--scene", "synth00", "--out", "db.npz"], capture_output=True,
                       text=True, cwd=tmp_path, timeout=600)
    one_error_line(r, "db.npz: File too large (the file-size limit (ulimit -f) was reached; the previous file is unchanged)")
    assert (tmp_path / "db.npz").read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".db.npz")) == []


def test_a_workdir_deleted_while_training_stops_with_one_line(tiny_cfg, pretrained, tmp_path):
    args = [sys.executable, str(ROOT / "bin" / "train"), "--stage", "finetune", "--from", str(pretrained), "--config", "tiny",
            "--workdir", "wd", "--quiet", "--set", "finetune.steps=100000", "--set", "run.checkpoint_every=100000",
            "--set", "run.log_every=2", *(a for o in FINETUNE for a in ("--set", o))]
    p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (tmp_path / "wd" / "metrics.jsonl").is_file():
            time.sleep(0.5)
        while (tmp_path / "wd").exists():  # the run may create a file while the tree is removed: remove again
            shutil.rmtree(tmp_path / "wd", ignore_errors=True)
        _, err = p.communicate(timeout=300)
    finally:
        p.kill()
    one_error_line(subprocess.CompletedProcess(args, p.returncode, "", err),
                   "wd: the workdir (or its run.json) was removed while training; stopped without writing into it")
    assert not (tmp_path / "wd").exists()


def test_a_sigterm_during_start_up_exits_130_with_a_message(tmp_path):
    """Before the command's own handler is installed (while jax and the package import), a SIGTERM is recorded
    and the command ends with 'interrupted' and status 130 before doing any work, not a silent 143."""
    cmd = [sys.executable, str(ROOT / "bin" / "reproduce"), "--config", "tiny", "--out", str(tmp_path / "rep")]
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Once the package's handler is installed (the kernel lists SIGTERM as caught) and while jax is still importing;
    # before it, in the interpreter's own start-up, no Python code can catch a signal.
    deadline = time.time() + 60
    while time.time() < deadline and not sigterm_caught(p.pid):
        time.sleep(0.005)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert err.rstrip().endswith("interrupted")


def test_make_synthetic_under_a_file_size_limit_keeps_the_previous_scenes(tmp_path):
    """bin/make-synthetic builds beside --out: a write failing in a render worker (``ulimit -f``) is one line, exit 2,
    with the previous scenes whole and no partial folder left; the workers stop (the early SIGTERM handler is the
    main process's only, so Pool.terminate ends them)."""
    args = ["--out", "synth", "--num-scenes", "2", "--sequences-per-scene", "2", "--n-train", "1",
            "--frames-per-sequence", "10", "--width", "160", "--height", "120", "--workers", "2"]
    assert cli(["make-synthetic", *args[:2], "--num-scenes", "1", *args[4:]], tmp_path).returncode == 0
    before = sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "synth").rglob("*"))
    r = subprocess.run(["bash", "-c", 'ulimit -f 4; exec "$0" "$@"', sys.executable, str(ROOT / "bin" / "make-synthetic"),
                        *args], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    errors = [line for line in r.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and re.fullmatch(r"error: synth/synth0\d/seq-0\d/frame-\d{6}\.(color|depth)\.png: File too "
                                             r"large \(the file-size limit \(ulimit -f\) was reached; the previous file is "
                                             r"unchanged\)", errors[0]), r.stderr[-2000:]
    assert sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "synth").rglob("*")) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["synth"]
