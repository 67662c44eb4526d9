"""PnP after retrieval (``inference.geometric``): exact on synthetic correspondences, its fallback to the head,
the database's geometry block (round trip and one test per bad-input class), and real 7-Scenes frames."""

import dataclasses

import numpy as np
import pytest

from distillpose_jax import geometry
from distillpose_jax.data.sevenscenes import SEVEN_SCENES_INTRINSICS, load_color, load_scene
from distillpose_jax.inference import LocalizeError
from distillpose_jax.inference import geometric
from distillpose_jax.inference.database import Database
from distillpose_jax.inference.geometric import GeometryIndex


def random_pose(rng):
    q = np.asarray(geometry.quat_canonical(geometry.quat_normalize(rng.normal(size=4))))
    return rng.normal(size=3), q


def correspondences(rng, n=200):
    """World points in front of a camera at a random pose, their pixels (7-Scenes camera), and unique random
    ORB-like descriptors shared by the two sides."""
    t, q = random_pose(rng)
    r = np.asarray(geometry.quat_to_rotmat(q))
    x_cam = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(1.0, 4.0, n)], 1)
    world = x_cam @ r.T + t
    k = SEVEN_SCENES_INTRINSICS
    uv = np.stack([k.fx * x_cam[:, 0] / x_cam[:, 2] + k.cx, k.fy * x_cam[:, 1] / x_cam[:, 2] + k.cy], 1)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return t, q, world.astype(np.float32), uv.astype(np.float32), desc


def test_solve_pnp_recovers_the_pose_of_exact_correspondences():
    rng = np.random.default_rng(0)
    t, q, world, uv, desc = correspondences(rng)
    valid = np.ones(len(world), bool)
    n, t_hat, q_hat = geometric.solve_pnp(uv, desc, desc, world, valid, SEVEN_SCENES_INTRINSICS.K)
    assert n == len(world)
    np.testing.assert_allclose(t_hat, t, atol=1e-3)
    assert float(geometry.rotation_error_deg(q_hat, q)) < 0.05


def test_solve_pnp_ignores_keypoints_without_depth_and_fails_cleanly():
    rng = np.random.default_rng(1)
    _, _, world, uv, desc = correspondences(rng)
    valid = np.zeros(len(world), bool)
    valid[:5] = True  # fewer than PnP's minimum with depth
    assert geometric.solve_pnp(uv, desc, desc, world, valid, SEVEN_SCENES_INTRINSICS.K) == (0, None, None)
    assert geometric.solve_pnp(uv, None, desc, world, valid, SEVEN_SCENES_INTRINSICS.K) == (0, None, None)


def index_of(world, desc):
    return GeometryIndex(np.array([0, len(world)]), desc, world, np.ones(len(world), bool), SEVEN_SCENES_INTRINSICS)


def test_refine_keeps_the_head_pose_below_min_inliers(monkeypatch):
    rng = np.random.default_rng(2)
    t, q, world, uv, desc = correspondences(rng)
    monkeypatch.setattr(geometric, "keypoints", lambda img: (uv, desc))  # the image's ORB, replaced by the truth
    head_t, head_q = np.zeros((1, 3), np.float32), np.array([[1.0, 0, 0, 0]], np.float32)
    image = np.zeros((480, 640, 3), np.uint8)
    t1, q1, n1 = geometric.refine([image], np.array([[0]]), head_t, head_q, index_of(world, desc))
    np.testing.assert_allclose(t1[0], t, atol=1e-3)
    assert n1[0] == len(world)
    t2, q2, n2 = geometric.refine([image], np.array([[0]]), head_t, head_q, index_of(world, desc),
                                  min_inliers=len(world) + 1)
    np.testing.assert_array_equal(t2, head_t)
    np.testing.assert_array_equal(q2, head_q)
    assert n2[0] == len(world)


def small_db(geo):
    n = len(geo)
    return Database(np.zeros((n, 4), np.float32), np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)),
                    [f"seq-01/frame-{i:06d}" for i in range(n)], "s", "fp", geometry=geo)


def test_database_geometry_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    _, _, world, _, desc = correspondences(rng, 50)
    geo = GeometryIndex(np.array([0, 20, 20, 50]), desc, world, rng.random(50) > 0.3, SEVEN_SCENES_INTRINSICS)
    small_db(geo).save(tmp_path / "db.npz")
    back = Database.load(tmp_path / "db.npz").geometry
    for field in ("offsets", "descriptors", "points", "valid"):
        np.testing.assert_array_equal(getattr(back, field), getattr(geo, field))
    assert back.intrinsics == geo.intrinsics and back.features == geometric.FEATURES
    d, p, v = back.frame(1)
    assert d.shape == (0, 32) and p.shape == (0, 3) and v.shape == (0,)


@pytest.mark.parametrize("change, message", [
    ({"offsets": np.array([0, 20, 10, 50])}, "geometry offsets must be 4 non-decreasing integers"),
    ({"descriptors": np.zeros((50, 16), np.uint8)}, "geometry descriptors must be uint8 (M, 32) ORB, got uint8 (50, 16)"),
    ({"points": np.full((50, 3), np.nan, np.float32)}, "geometry points must be 50 finite float (x, y, z)"),
    ({"valid": np.ones(50, np.uint8)}, "geometry valid must be 50 booleans, got uint8 (50,)"),
    ({"features": "sift-2000"}, "geometry features 'sift-2000', this version reads 'orb-2000'"),
])
def test_database_geometry_bad_input_names_the_file(tmp_path, change, message):
    rng = np.random.default_rng(4)
    _, _, world, _, desc = correspondences(rng, 50)
    geo = GeometryIndex(np.array([0, 20, 20, 50]), desc, world, np.ones(50, bool), SEVEN_SCENES_INTRINSICS)
    path = tmp_path / "db.npz"
    small_db(dataclasses.replace(geo, **change)).save(path)
    with pytest.raises(LocalizeError) as e:
        Database.load(path)
    assert str(e.value).startswith(f"{path}: ") and message in str(e.value)


def test_database_geometry_arrays_without_meta_are_refused(tmp_path):
    rng = np.random.default_rng(5)
    _, _, world, _, desc = correspondences(rng, 10)
    path = tmp_path / "db.npz"
    small_db(GeometryIndex(np.array([0, 10]), desc, world, np.ones(10, bool), SEVEN_SCENES_INTRINSICS)).save(path)
    z = dict(np.load(path))
    meta = z["meta"].tobytes().decode().replace('"geometry"', '"geometry_old"')
    z["meta"] = np.frombuffer(meta.encode(), np.uint8)
    np.savez(path, **z)
    with pytest.raises(LocalizeError, match="geometry arrays and meta 'geometry' .* must come together"):
        Database.load(path)


def test_pnp_on_real_7scenes_frames_beats_the_neighbour(sample_root):
    """Real RedKitchen frames 20-50 frames apart: each seq-01 frame against its neighbours in the sequence, lifted
    with their depth. PnP finds the frame's pose far closer than the neighbour's own pose."""
    sc = load_scene(sample_root, "redkitchen")
    frames = sorted([f for f in sc.train + sc.test if f.sequence == "seq-01"], key=lambda f: f.index)
    geo = geometric.build_geometry(frames, sc.intrinsics, progress=False)
    assert len(geo) == len(frames) and geo.valid.mean() > 0.5

    errs, base = [], []
    for i in range(1, len(frames) - 1):
        cand = np.array([[i - 1, i + 1]])
        ref = frames[i - 1]
        t, q, n = geometric.refine([load_color(frames[i].color_path)], cand, ref.t[None], ref.q[None], geo)
        errs.append(float(np.linalg.norm(t[0] - frames[i].t)))
        base.append(float(np.linalg.norm(ref.t - frames[i].t)))
    assert np.median(errs) < 0.5 * np.median(base), (errs, base)


def test_refine_uses_each_querys_own_camera(monkeypatch):
    """One camera per query (a capture with per-image intrinsics): None means the database's scene camera, a
    wrong one gives a wrong pose, and a list of the wrong length is refused."""
    from distillpose_jax.data.sevenscenes import Intrinsics

    rng = np.random.default_rng(6)
    t, q, world, uv, desc = correspondences(rng)
    monkeypatch.setattr(geometric, "keypoints", lambda img: (uv, desc))
    head_t, head_q = np.zeros((2, 3), np.float32), np.tile(np.array([1.0, 0, 0, 0], np.float32), (2, 1))
    images = [np.zeros((480, 640, 3), np.uint8)] * 2
    other = Intrinsics(400.0, 400.0, 320.0, 240.0, 640, 480)
    t_hat, _, _ = geometric.refine(images, np.array([[0], [0]]), head_t, head_q, index_of(world, desc),
                                   intrinsics=[None, other], min_inliers=1)
    np.testing.assert_allclose(t_hat[0], t, atol=1e-3)
    assert np.linalg.norm(t_hat[1] - t) > 0.05
    with pytest.raises(LocalizeError, match="1 query intrinsics for 2 queries"):
        geometric.refine(images, np.array([[0], [0]]), head_t, head_q, index_of(world, desc), intrinsics=[None])


def test_refine_leaves_rows_without_an_image_to_the_head(monkeypatch):
    """A None image (a batch's padding row) is not refined: the head's pose, 0 inliers, no keypoints computed."""
    rng = np.random.default_rng(7)
    _, _, world, uv, desc = correspondences(rng)
    calls = []
    monkeypatch.setattr(geometric, "keypoints", lambda img: calls.append(1) or (uv, desc))
    head_t, head_q = np.ones((2, 3), np.float32), np.tile(np.array([1.0, 0, 0, 0], np.float32), (2, 1))
    t, q, n = geometric.refine([np.zeros((480, 640, 3), np.uint8), None], np.array([[0], [0]]), head_t, head_q,
                               index_of(world, desc))
    assert len(calls) == 1 and n[1] == 0 and n[0] == len(world)
    np.testing.assert_array_equal(t[1], head_t[1])
    np.testing.assert_array_equal(q[1], head_q[1])
