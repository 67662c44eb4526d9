"""Capture-format importers: round trips from a synthetic scene, and one clear error per bad input."""

import json
import shutil

import cv2
import numpy as np
import pytest

from distillpose_jax.data import DatasetError, load_dataset, load_depth, load_scene
from distillpose_jax.data.importers import OPENGL_TO_OPENCV, associate, import_nerfstudio, import_tum
from distillpose_jax.geometry import rotmat_to_quat


def _frames(tiny_synthetic):
    scene = load_dataset(tiny_synthetic)["synth00"]
    return scene, scene.train + scene.test


def _write_tum(scene, frames, d, jitter=0.004):
    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    rgb, dep, gt = ["# timestamp filename"], ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for k, f in enumerate(frames):
        t = 1000.0 + k / 30.0
        shutil.copyfile(f.color_path, d / "rgb" / f"{t:.6f}.png")
        raw = cv2.imread(str(f.depth_path), cv2.IMREAD_UNCHANGED).astype(np.float64)
        raw[raw == 65535] = 0
        cv2.imwrite(str(d / "depth" / f"{t + jitter:.6f}.png"), np.round(raw * 5).astype(np.uint16))  # 5000 / m
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + jitter:.6f} depth/{t + jitter:.6f}.png")
        w, x, y, z = np.asarray(rotmat_to_quat(f.pose[:3, :3]), np.float64)
        gt.append(f"{t - jitter:.6f} " + " ".join(f"{v:.9f}" for v in (*f.pose[:3, 3], x, y, z, w)))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (d / name).write_text("\n".join(lines) + "\n")


def test_associate_is_greedy_unique_and_tolerant():
    assert associate([0.0, 0.1, 0.2], [0.01, 0.105, 0.5], 0.02) == [(0, 0), (1, 1)]
    assert associate([0.0, 0.0008], [0.0006], 0.02) == [(1, 0)]  # closest wins, each entry once


def test_tum_round_trip(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames, tmp_path / "tum")
    report = import_tum(tmp_path / "tum", tmp_path / "root" / "mine", test_every=4,
                        intrinsics=(scene.intrinsics.fx, scene.intrinsics.fy, scene.intrinsics.cx, scene.intrinsics.cy))
    assert report["frames"] == len(frames) and not report["skipped"]
    back = load_scene(tmp_path / "root", "mine")
    order = back.train + back.test
    assert len(back.test) == len(frames) // 4
    imported = [f for f in sorted(order, key=lambda f: (f.sequence, f.index))]
    train_src = [f for k, f in enumerate(frames) if k % 4 != 3]
    test_src = [f for k, f in enumerate(frames) if k % 4 == 3]
    for src, dst in zip(train_src + test_src, imported):
        np.testing.assert_allclose(dst.pose, src.pose, atol=1e-6)
        np.testing.assert_array_equal(cv2.imread(str(dst.color_path)), cv2.imread(str(src.color_path)))
        np.testing.assert_allclose(load_depth(dst.depth_path), load_depth(src.depth_path), atol=1e-3)
    assert back.intrinsics == scene.intrinsics


def test_tum_bad_inputs(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    with pytest.raises(DatasetError, match=r"groundtruth.txt: not found \(a TUM RGB-D sequence has"):
        shutil.copytree(tmp_path / "tum", tmp_path / "nogt")
        (tmp_path / "nogt" / "groundtruth.txt").unlink()
        import_tum(tmp_path / "nogt", tmp_path / "o1")
    with pytest.raises(DatasetError, match=r"no colour image has a depth image within 0.001 s"):
        import_tum(tmp_path / "tum", tmp_path / "o2", max_difference=0.001)
    next((tmp_path / "tum" / "rgb").iterdir()).unlink()
    with pytest.raises(DatasetError, match=r"\.png: named in rgb.txt but not found"):
        import_tum(tmp_path / "tum", tmp_path / "o3")


def _write_nerfstudio(scene, frames, d):
    (d / "images").mkdir(parents=True)
    intr = scene.intrinsics
    out = {"fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy, "w": intr.width, "h": intr.height,
           "frames": []}
    for k, f in enumerate(frames):
        shutil.copyfile(f.color_path, d / "images" / f"{k:04d}.png")
        gl = f.pose @ np.linalg.inv(OPENGL_TO_OPENCV)
        out["frames"].append({"file_path": f"images/{k:04d}.png", "transform_matrix": gl.tolist()})
    (d / "transforms.json").write_text(json.dumps(out))


def test_nerfstudio_round_trip_and_bad_inputs(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_nerfstudio(scene, frames, tmp_path / "ns")
    report = import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "mine", test_every=5)
    assert report["frames"] == len(frames)
    back = load_scene(tmp_path / "root", "mine")
    src = [f for k, f in enumerate(frames) if k % 5 != 4] + [f for k, f in enumerate(frames) if k % 5 == 4]
    for a, b in zip(src, back.train + back.test):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
    assert back.intrinsics == scene.intrinsics
    (tmp_path / "ns" / "images" / "0002.png").unlink()
    with pytest.raises(DatasetError, match=r"images/0002.png: named in transforms.json \(frame 2\) but not found"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "o1")
    (tmp_path / "ns" / "transforms.json").write_text("{}")
    with pytest.raises(DatasetError, match=r"transforms.json: expected JSON with a 'frames' list"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "o2")
