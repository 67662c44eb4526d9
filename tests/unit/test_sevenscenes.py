import json
import re
import shutil

import numpy as np
import pytest
from reference import rescale_sequence

from distillpose_jax import geometry
from distillpose_jax.data import (
    DatasetError,
    load_color,
    load_dataset,
    load_depth,
    load_scene,
    read_pose,
)


def test_real_sample_loads(sample_root):
    scene = load_scene(sample_root, "redkitchen")
    assert len(scene.train) == 14 and len(scene.test) == 6
    assert {f.sequence for f in scene.train} == {"seq-01"} and {f.sequence for f in scene.test} == {"seq-02"}
    f = scene.train[0]
    assert f.name == "/seq-01/frame-000000.color.png"
    np.testing.assert_allclose(f.pose[0, 0], 0.9093129)
    np.testing.assert_allclose(f.t, f.pose[:3, 3])
    np.testing.assert_allclose(np.asarray(geometry.quat_to_rotmat(f.q)), f.pose[:3, :3], atol=2e-3)
    assert f.q[0] >= 0
    np.testing.assert_allclose(scene.intrinsics.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    rgb = load_color(f.color_path)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    depth = load_depth(f.depth_path)
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    assert (depth == 0).mean() > 0.05  # the 65535 holes are masked to 0
    assert 0.3 < np.median(depth[depth > 0]) < 5.0  # metres


@pytest.fixture
def scene_copy(tiny_synthetic, tmp_path):
    shutil.copytree(tiny_synthetic / "synth00", tmp_path / "synth00")
    return tmp_path


def test_missing_split_file(scene_copy):
    (scene_copy / "synth00" / "TestSplit.txt").unlink()
    with pytest.raises(DatasetError, match=r"TestSplit.txt: split file not found"):
        load_scene(scene_copy, "synth00")


def test_sequence_listed_but_absent(scene_copy):
    (scene_copy / "synth00" / "TrainSplit.txt").write_text("sequence1\nsequence7\n")
    with pytest.raises(DatasetError, match=r"seq-07: sequence listed in the split file but the folder is missing"):
        load_scene(scene_copy, "synth00")


def test_bad_split_line(scene_copy):
    (scene_copy / "synth00" / "TrainSplit.txt").write_text("sequence1\nbanana\n")
    with pytest.raises(DatasetError, match=r"TrainSplit.txt:2: expected a line like 'sequence1'"):
        load_scene(scene_copy, "synth00")


def test_truncated_and_missing_images(scene_copy):
    png = scene_copy / "synth00" / "seq-01" / "frame-000000.color.png"
    png.write_bytes(png.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"frame-000000.color.png: unreadable or truncated image"):
        load_color(png)
    with pytest.raises(DatasetError, match=r"nothere.png: image file not found"):
        load_color(scene_copy / "nothere.png")
    with pytest.raises(DatasetError, match="must be single-channel uint16"):
        load_depth(scene_copy / "synth00" / "seq-01" / "frame-000001.color.png")


@pytest.mark.parametrize(
    "text, message",
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", r"must be a 4x4 matrix"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", r"non-finite"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n", r"not numeric"),
        ("1 0.1 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"not a rotation within 0.01"),
        ("-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"not a rotation"),  # a reflection
    ],
)
def test_bad_pose_files(scene_copy, text, message):
    path = scene_copy / "synth00" / "seq-01" / "frame-000002.pose.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as err:
        read_pose(path)
    assert "frame-000002.pose.txt" in str(err.value)
    with pytest.raises(DatasetError, match=message):
        load_scene(scene_copy, "synth00")  # the loader reports the same file


def test_empty_folder_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no scene folders"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="scene folder not found"):
        load_scene(tmp_path, "chess")
    (tmp_path / "TrainSplit.txt").write_text("sequence1\n")  # --data ROOT/SCENE instead of ROOT
    with pytest.raises(DatasetError, match=re.escape(f"{tmp_path}: this is a scene folder, not a dataset root; use the "
                                                     f"parent folder ({tmp_path.resolve().parent})")):
        load_dataset(tmp_path)


@pytest.mark.parametrize("field,value,message", [
    ("fx", True, "fx must be a number, got True"),
    ("fy", "585", "fy must be a number, got '585'"),
    ("width", 80.7, "width must be a whole number of pixels, got 80.7"),
    ("height", None, "height must be a number, got None"),
])
def test_intrinsics_fields_are_checked_by_type(tmp_path, field, value, message):
    from distillpose_jax.data.cameras import read_intrinsics
    from distillpose_jax.data.sevenscenes import DatasetError

    d = {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, field: value}
    (tmp_path / "intrinsics.json").write_text(json.dumps(d))
    with pytest.raises(DatasetError, match=re.escape(f"{tmp_path / 'intrinsics.json'}: {message}")):
        read_intrinsics(tmp_path)
    (tmp_path / "intrinsics.json").write_text("[1, 2]")
    with pytest.raises(DatasetError, match="expected a JSON object"):
        read_intrinsics(tmp_path)


@pytest.mark.parametrize("shape", [(1, 1), (120, 160), (64, 48)])
def test_colour_images_of_another_size_than_the_scene_are_refused(tiny_synthetic, tmp_path, shape):
    """A colour image whose size is not the scene's intrinsics is one line naming it, not squashed."""
    import shutil

    import cv2

    from distillpose_jax.data.pipeline import ImageStore
    from distillpose_jax.data.sevenscenes import DatasetError, load_dataset

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    victim = sorted((data / "synth00").rglob("*.color.png"))[3]
    cv2.imwrite(str(victim), np.zeros(shape + (3,), np.uint8))
    with pytest.raises(DatasetError, match=re.escape(f"{victim}: colour image is {shape[1]}x{shape[0]}, the scene's "
                                                     "intrinsics say 80x60")):
        ImageStore(load_dataset(data), 32, cache_dir=tmp_path / "cache", progress=False)


def test_pose_translations_beyond_a_scene_are_refused(tmp_path):
    from distillpose_jax.data.sevenscenes import DatasetError, read_pose

    pose = np.eye(4)
    pose[0, 3] = 1e30
    np.savetxt(tmp_path / "p.pose.txt", pose)
    with pytest.raises(DatasetError, match=re.escape(f"{tmp_path / 'p.pose.txt'}: translation [1e+30, 0.0, 0.0] is "
                                                     "beyond 100000 m")):
        read_pose(tmp_path / "p.pose.txt")


def test_per_frame_intrinsics_are_read_checked_and_fingerprinted(tiny_synthetic, tmp_path):
    from distillpose_jax.data.pipeline import ImageStore
    from distillpose_jax.data.sevenscenes import data_fingerprint

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    before = data_fingerprint(load_dataset(data))
    own = rescale_sequence(data / "synth00", "seq-02", 2)
    scenes = load_dataset(data)
    sc = scenes["synth00"]
    frames = sc.train + sc.test
    assert {f.intrinsics for f in frames if f.sequence == "seq-02"} == {own}
    assert all(f.intrinsics is None for f in frames if f.sequence != "seq-02")
    assert sc.frame_intrinsics(next(f for f in frames if f.sequence == "seq-02")) == own
    assert data_fingerprint(scenes) != before  # another camera is other data
    ImageStore(scenes, 32, cache_dir=tmp_path / "cache", progress=False)  # 40x30 frames match their own camera
    # a colour image that is not its own camera's size is refused, naming that camera
    import cv2

    victim = sorted((data / "synth00" / "seq-02").glob("*.color.png"))[0]
    cv2.imwrite(str(victim), np.zeros((60, 80, 3), np.uint8))
    with pytest.raises(DatasetError, match=re.escape(f"{victim}: colour image is 80x60, its own intrinsics say 40x30")):
        ImageStore(load_dataset(data), 32, cache_dir=tmp_path / "cache2", progress=False)
    bad = victim.parent / "frame-000001.intrinsics.json"
    bad.write_text(json.dumps({"fx": 1.0}))
    with pytest.raises(DatasetError, match=re.escape(f"{bad}: expected JSON with fx, fy, cx, cy, width, height (missing fy")):
        load_dataset(data)


def test_the_7scenes_layout_has_a_colour_camera_and_intrinsics_json_its_own(sample_root, tmp_path):
    """Without intrinsics.json: depth 585 px, colour 525 px (7-Scenes does not register them); with one, one camera
    unless it names "color"."""
    from distillpose_jax.infra import atomic
    from distillpose_jax.data.cameras import SEVEN_SCENES_COLOR_INTRINSICS, SEVEN_SCENES_INTRINSICS, read_color_intrinsics

    sc = load_scene(sample_root, "redkitchen")
    assert sc.intrinsics == SEVEN_SCENES_INTRINSICS and sc.color_camera == SEVEN_SCENES_COLOR_INTRINSICS
    assert sc.seven_scenes_layout and sc.units == "m"
    cam = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    atomic.write_json(tmp_path / "intrinsics.json", cam)
    assert read_color_intrinsics(tmp_path) is None
    atomic.write_json(tmp_path / "intrinsics.json", cam | {"color": cam | {"fx": 510.0}})
    assert read_color_intrinsics(tmp_path).fx == 510.0
    atomic.write_json(tmp_path / "intrinsics.json", cam | {"color": cam | {"fx": -1}})
    with pytest.raises(DatasetError, match='intrinsics.json: "color": fx, fy, width and height must be positive'):
        read_color_intrinsics(tmp_path)
