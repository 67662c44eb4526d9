import json

import numpy as np

from distillpose_jax import geometry
from distillpose_jax.data import load_color, load_dataset, load_depth
from distillpose_jax.data.synthetic import RoomLayout, SyntheticConfig, _scene_layout, render


def test_reader_loads_what_the_generator_writes(tiny_synthetic):
    ds = load_dataset(tiny_synthetic)
    assert list(ds) == ["synth00", "synth01"]
    for scene in ds.values():
        assert len(scene.train) == 32 and len(scene.test) == 16
        assert scene.intrinsics.image_size == (80, 60)
        np.testing.assert_allclose(scene.intrinsics.fx, 585 * 80 / 640)
        f = scene.train[5]
        assert load_color(f.color_path).shape == (60, 80, 3)
        depth = load_depth(f.depth_path)
        assert depth.shape == (60, 80) and 0.0 < (depth == 0).mean() < 0.5
    # Scenes have different layouts.
    a, b = (json.loads((tiny_synthetic / n / "scene.json").read_text()) for n in ("synth00", "synth01"))
    assert a["size"] != b["size"]


def test_generation_is_deterministic(tiny_synthetic, tmp_path):
    from distillpose_jax.data.synthetic import generate_dataset

    cfg = SyntheticConfig(num_scenes=1, sequences_per_scene=2, n_train=1, frames_per_sequence=3, width=40, height=30, seed=5)
    generate_dataset(tmp_path / "a", cfg, verbose=False, workers=1)
    generate_dataset(tmp_path / "b", cfg, verbose=False, workers=2)
    for rel in ("synth00/seq-02/frame-000002.color.png", "synth00/seq-02/frame-000002.depth.png",
                "synth00/seq-01/frame-000001.pose.txt"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()


def test_rendered_depth_lies_on_the_known_geometry(tiny_synthetic):
    scene = load_dataset(tiny_synthetic)["synth00"]
    layout: RoomLayout = _scene_layout(SyntheticConfig(num_scenes=2, sequences_per_scene=3, n_train=2,
                                                        frames_per_sequence=16, width=80, height=60, seed=3), 0)
    json_layout = json.loads((tiny_synthetic / "synth00" / "scene.json").read_text())
    np.testing.assert_allclose(layout.size, json_layout["size"])
    intr = scene.intrinsics
    for f in scene.train[::7]:
        depth = load_depth(f.depth_path)
        v, u = np.nonzero(depth > 0)
        pts_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1) * depth[v, u, None]
        pts = pts_cam @ f.pose[:3, :3].T + f.pose[:3, 3]
        dist = layout.signed_distance(pts)
        # Kinect-like noise is 1.5 mm * z^2 and quantisation 1 mm: within a few cm everywhere.
        assert np.median(dist) < 0.01 and np.quantile(dist, 0.99) < 0.05


def test_depth_of_a_camera_facing_a_wall():
    layout = _scene_layout(SyntheticConfig(), 0)
    layout.box_min = layout.box_min[:0]  # empty room
    layout.box_max = layout.box_max[:0]
    cfg = SyntheticConfig(width=64, height=48)
    pose = np.eye(4)
    # Camera at x = 1 looking along -x at the x = 0 wall: forward (-1, 0, 0), right (0, 1, 0), down (0, 0, -1).
    pose[:3, :3] = np.array([[0, 0, -1], [1, 0, 0], [0, -1, 0]], float)
    pose[:3, 3] = [1.0, layout.size[1] / 2, layout.size[2] / 2]
    _, depth_mm, depth = render(layout, pose, cfg.intrinsics, np.random.default_rng(0), hole_fraction=0.0)
    np.testing.assert_allclose(depth, 1.0, atol=1e-9)  # z-depth of a fronto-parallel wall
    err_mm = depth_mm.astype(int) - 1000  # 1.5 mm noise at 1 m, rounded to mm
    assert abs(err_mm.mean()) < 0.2 and np.abs(err_mm).max() <= 9


def test_overlap_consecutive_high_opposite_low(tiny_synthetic):
    scene = load_dataset(tiny_synthetic)["synth01"]
    fr = scene.train[:16]  # one sequence
    K, size = scene.intrinsics.K, scene.intrinsics.image_size
    consecutive = [float(geometry.frustum_overlap(load_depth(a.depth_path), a.pose, b.pose, K, size, 2)) for a, b in zip(fr, fr[1:])]
    assert np.median(consecutive) > 0.7
    f = fr[0]
    opposite = f.pose.copy()
    opposite[:3, :3] = f.pose[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # same centre, turned 180 deg about its y axis
    assert float(geometry.frustum_overlap(load_depth(f.depth_path), f.pose, opposite, K, size, 2)) < 0.05


_TINY = SyntheticConfig(num_scenes=1, sequences_per_scene=2, n_train=1, frames_per_sequence=2, width=40, height=30, seed=7)


def test_cache_generation_loses_a_race_to_another_process_without_harm(tmp_path, monkeypatch):
    """Another process (a second host, a parallel worker) renames its copy into place while this one generates:
    this one keeps the finished folder, drops its own copy, and leaves no partial folder behind."""
    from distillpose_jax.data import defaults

    monkeypatch.setenv("DISTILLPOSE_CACHE", str(tmp_path))
    out = tmp_path / defaults.synthetic_key(_TINY)
    real = defaults.generate_dataset

    def generate_while_another_finishes(root, cfg, verbose=True):
        real(root, cfg, verbose=False, workers=1)
        real(out, cfg, verbose=False, workers=1)  # the other process's copy, complete, renamed into place
        (out / defaults.COMPLETE_MARKER).write_text("ok\n")

    monkeypatch.setattr(defaults, "generate_dataset", generate_while_another_finishes)
    assert defaults.ensure_synthetic(_TINY, verbose=False) == out
    assert (out / defaults.COMPLETE_MARKER).is_file() and len(load_dataset(out)["synth00"].train) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


def test_cache_generation_removes_only_dead_partials(tmp_path, monkeypatch):
    import os
    import socket

    from distillpose_jax.data import defaults

    monkeypatch.setenv("DISTILLPOSE_CACHE", str(tmp_path))
    key, host = defaults.synthetic_key(_TINY), socket.gethostname()
    dead, live, other = (tmp_path / f"{key}.partial-{h}-{pid}" for h, pid in
                         ((host, 2 ** 22 + 1), (host, os.getppid()), ("another-host", 2 ** 22 + 1)))
    for d in (dead, live, other):
        (d / "synth00").mkdir(parents=True)
    out = defaults.ensure_synthetic(_TINY, verbose=False)
    assert (out / defaults.COMPLETE_MARKER).is_file()
    assert not dead.exists() and live.is_dir() and other.is_dir()

