"""The command-line tools as a user runs them (subprocesses, tiny sizes)."""

import json
import re
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


def run(args, tmp_path, **kw):
    env = dict(os.environ, DISTILLPOSE_CACHE=str(tmp_path / "cache"))
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900, **kw)


def test_make_synthetic_and_make_pairs(tmp_path):
    r = run([str(ROOT / "bin" / "make-synthetic"), "--out", "synth", "--num-scenes", "1", "--sequences-per-scene", "2",
             "--n-train", "1", "--frames-per-sequence", "20", "--width", "80", "--height", "60", "--workers", "1"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "synth00" in r.stdout and (tmp_path / "synth" / "synth00" / "TrainSplit.txt").is_file()
    r = run([str(ROOT / "bin" / "make-pairs"), "--kind", "camnet", "--data", "synth", "--out", "q.txt", "--plot",
             "--config", "tiny", "--set", "camnet.candidates=19"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "median" in r.stdout and (tmp_path / "q.txt").is_file() and (tmp_path / "q.txt.png").is_file()
    r = run([str(ROOT / "bin" / "make-pairs"), "--kind", "nnnet", "--data", "synth", "--out", "p.txt",
             "--config", "tiny"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "NN-Net pairs" in r.stdout and len((tmp_path / "p.txt").read_text().splitlines()) > 5


def test_make_pairs_reports_a_bad_list_cleanly(tmp_path, sample_root):
    bad = tmp_path / "bad.txt"
    bad.write_text("/seq-01/frame-000000.color.png /seq-01/frame-000001.color.png 5 0 0 0 1 0 0\n")
    r = run([str(ROOT / "bin" / "make-pairs"), "--kind", "nnnet", "--data", str(sample_root), "--read", str(bad)], tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().endswith("bad.txt:1: expected 10 columns (img1 img2 scene_id t_x t_y t_z q_w q_x q_y q_z), got 9")


def test_real_sample_pairs_and_quadruplets(tmp_path, sample_root):
    """Every generator runs on the real 7-Scenes frames (14 training frames: small, but real)."""
    r = run([str(ROOT / "bin" / "make-pairs"), "--kind", "nnnet", "--data", str(sample_root), "--out", "p.txt",
             "--set", "nnnet.min_overlap=0.05"], tmp_path)
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert lines and all(line.split()[2] == "5" for line in lines)  # redkitchen keeps its 7-Scenes id
    r = run([str(ROOT / "bin" / "make-pairs"), "--kind", "camnet", "--data", str(sample_root), "--out", "q.txt",
             "--set", "camnet.medium_min_rotation_deg=10", "--set", "camnet.medium_min_overlap=0.1",
             "--set", "camnet.hard_min_overlap=0.0"], tmp_path)
    assert r.returncode == 0, r.stderr
    quads = (tmp_path / "q.txt").read_text().splitlines()
    assert [q for q in quads if not q.startswith("#")] and "CamNet quadruplets" in r.stdout


@pytest.mark.slow
def test_reproduce_reduced_end_to_end(tmp_path):
    """Two pretraining seeds, selected on held-out training frames, fine-tuned and evaluated alone and as an
    ensemble; a rerun resumes."""
    cmd = [str(ROOT / "bin" / "reproduce"), "--config", "tiny", "--out", "rep", "--variants", "PA+H",
           "--set", "data.holdout_fraction=0.2", "--set", "run.pretrain_seeds=2", "--set", "run.ensemble=true",
           "--set", "pretrain.steps=4"]  # what is checked is the study's plumbing, not what 24 steps learn
    r = run(cmd, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((tmp_path / "rep" / "results.json").read_text())
    names = [row["name"] for row in doc["rows"]]
    assert names == ["NN-Net (ours)", "L4 (PL)", "L3 (PL)", "L2 (PL)", "L1 (PL)", "L1 (PL+PA+H)",
                     "L1 (PL+PA+H), half step", "L1 (PL+PA+H), gated", "L1 (PL+PA+H), top-10 fusion",
                     "L1 (PL+PA+H), ensemble of 2", "Thumbnail (floor)"]  # PnP: left out, the renders have no ORB keypoints
    assert (tmp_path / "rep" / "plots" / "error_vs_rejection.png").is_file()
    assert "80 % most confident" in (tmp_path / "rep" / "tables.md").read_text()
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    members = summary["ensembles"]["L1 (PL+PA+H)"]
    ens = next(row for row in doc["rows"] if row["kind"] == "ensemble")
    assert ens["workdir"] == ",".join(members) and len(members) == 2
    other = json.loads((Path(members[1]) if Path(members[1]).is_absolute() else tmp_path / members[1]).joinpath("run.json").read_text())
    assert set(summary["timings_s"]) >= {"data", "pretrain seed 0", "pretrain seed 1", "finetune L1 (PL+PA+H)", "evaluate"}
    assert "Pose Regression" in (tmp_path / "rep" / "tables.md").read_text()
    sel = json.loads((tmp_path / "rep" / "pretrain_selection.json").read_text())
    assert [run_["workdir"].rsplit("/", 1)[1] for run_ in sel["runs"]] == ["pretrain-seed0", "pretrain-seed1"]
    best = min(sel["runs"], key=lambda x: x["score"])["workdir"]
    assert sel["selected"] == best == summary["workdirs"][0] and "fine-tuning from pretrain-seed" in r.stderr
    ft_run = json.loads((tmp_path / "rep" / "finetune-PL+PA+H" / "run.json").read_text())
    assert ft_run["source"] == best and other["source"] != best and "pretrain-seed" in other["source"]
    assert list((tmp_path / "rep" / "tb").glob("events.out.tfevents.*"))
    # one progress bar per long piece of work, each with its true total: none of a single item
    bars = {}
    for desc, total in re.findall(r"([^\r\n|:]+): +\d+%\|[^|\r\n]*\| *\d+/(\d+) \[", r.stderr):
        bars.setdefault(desc.strip(), set()).add(int(total))
    assert bars and all(min(t) > 1 for t in bars.values()), bars
    assert set(doc["sources"]["models"]) == {*summary["workdirs"], *members} and all(doc["sources"]["models"].values())
    # A second run reuses every finished stage, the evaluation included.
    tables = (tmp_path / "rep" / "tables.md").read_text()
    r2 = run(cmd, tmp_path)
    assert r2.returncode == 0 and "resuming" in r2.stderr
    assert "evaluate: finished already" in r2.stderr and "row 1/" not in r2.stderr
    assert (tmp_path / "rep" / "tables.md").read_text() == tables


def test_import_scene_reports_cameras_and_skipped_frames(tiny_synthetic, tmp_path):
    """A capture with absent images and one camera per image, as bin/import-scene's user sees it."""
    import cv2
    import numpy as np

    from distillpose_jax.data import load_dataset
    from distillpose_jax.data.importers import OPENGL_TO_OPENCV

    scene = load_dataset(tiny_synthetic)["synth00"]
    src = tmp_path / "ns"
    (src / "images").mkdir(parents=True)
    intr = scene.intrinsics
    doc = {"fl_x": intr.fx, "fl_y": intr.fy, "frames": []}
    for k, f in enumerate(scene.train[:8]):
        img = cv2.imread(str(f.color_path))[:, k % 2:]
        if k != 3:  # frame 3's image is absent
            cv2.imwrite(str(src / "images" / f"{k}.jpg"), img)
        doc["frames"].append({"file_path": f"images/{k}.jpg", "transform_matrix": (f.pose @ OPENGL_TO_OPENCV).tolist(),
                              "cx": intr.cx - k % 2, "cy": intr.cy, "w": img.shape[1], "h": img.shape[0]})
    (src / "transforms.json").write_text(json.dumps(doc))
    r = run([str(ROOT / "bin" / "import-scene"), "--from", "nerfstudio", str(src), "--out", "root/mine",
             "--test-every", "3"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "wrote root/mine: 7 frames (5 train in seq-01, 2 test in seq-02; 2 cameras; 1 skipped, listed below)" in r.stdout
    assert "skipped images/3.jpg (frame 3): image not found" in r.stdout
    assert np.isclose(json.loads(next((tmp_path / "root" / "mine").rglob("*.intrinsics.json")).read_text())["cx"],
                      intr.cx - 1) or np.isclose(json.loads((tmp_path / "root" / "mine" / "intrinsics.json").read_text())["cx"],
                                                 intr.cx - 1)
