"""3-D points without depth (``pnp.triangulation``, ``data.viewing``): exact points from exact views, the
minimum track length, epipolar rejection of a wrong match, and the camera-to-subject distance."""

import numpy as np
import pytest

from distillpose_jax.data.cameras import Intrinsics
from distillpose_jax.data.viewing import subject_distance
from distillpose_jax.pnp import triangulation

pytest.importorskip("pycolmap")
CAM = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)


def look_at(centre, target):
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    pose[:3, 3] = centre
    return pose


def ring(n=8, radius=2.0, arc=0.8):
    """Cameras on an arc of a circle round the origin, each looking at it."""
    angles = np.linspace(-arc / 2, arc / 2, n)
    return np.stack([look_at(np.array([radius * np.sin(a), 0.0, -radius * np.cos(a)]), np.zeros(3)) for a in angles])


def project(points, pose):
    x = (points - pose[:3, 3]) @ pose[:3, :3]
    return np.stack([CAM.fx * x[:, 0] / x[:, 2] + CAM.cx, CAM.fy * x[:, 1] / x[:, 2] + CAM.cy], 1)


def test_subject_distance_is_where_the_axes_meet():
    assert subject_distance(ring(10, radius=2.0)) == pytest.approx(2.0, rel=1e-6)
    parallel = np.stack([np.eye(4)] * 3)
    parallel[:, 0, 3] = [0.0, 1.0, 2.0]
    assert subject_distance(parallel) is None


def test_exact_views_triangulate_to_the_points_and_short_tracks_get_none():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, (300, 3))
    poses = ring()
    desc = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    uv = [project(points, p).astype(np.float32) for p in poses]
    descs = [desc.copy() for _ in poses]
    descs[0][:10] = rng.integers(0, 256, (10, 32), dtype=np.uint8)  # seen by frame 0 under other descriptors
    out, _ = triangulation.triangulate(uv, descs, poses, [CAM] * len(poses), scale=2.0, progress=False)
    centres = poses[:, :3, 3]
    for i, (valid, pts, angles) in enumerate(out):
        assert valid[10:].mean() > 0.95
        np.testing.assert_allclose(pts[valid], points[valid], atol=1e-4)
        assert angles.dtype == np.uint8 and not angles[~valid].any()
        k = np.flatnonzero(valid)[-1]  # seen by every frame: its widest angle is between the two ends of the arc
        assert angles[k] == triangulation.widest_angle(centres[[0, -1]], points[k])
    assert not out[0][0][:10].any()  # unmatched in frame 0: no point for its keypoints there


def test_matching_within_vocabulary_nodes_keeps_the_matches_inside_the_nodes_searched():
    """One node for every descriptor: the same points as brute force. Two nodes per descriptor, frame 0's first
    100 keypoints listed with their true node second: still matched; with it absent: no point in frame 0."""
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.5, 0.5, (200, 3))
    poses = ring(6)
    desc = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    uv = [project(points, p).astype(np.float32) for p in poses]
    brute, _ = triangulation.triangulate(uv, [desc] * 6, poses, [CAM] * 6, scale=2.0, progress=False)
    one = [np.zeros((200, 1), np.int64)] * 6
    by_node, _ = triangulation.triangulate(uv, [desc] * 6, poses, [CAM] * 6, scale=2.0, progress=False,
                                           nodes=one, n_nodes=1)
    for (v1, p1, _), (v2, p2, _) in zip(brute, by_node):
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_allclose(p1[v1], p2[v2], atol=1e-5)
    own = np.arange(200) % 3
    searched = [np.stack([own, (own + 1) % 3], 1) for _ in range(6)]
    searched[0] = searched[0].copy()
    searched[0][:100] = np.stack([(own[:100] + 1) % 3, own[:100]], 1)  # the own node second: still searched
    out, _ = triangulation.triangulate(uv, [desc] * 6, poses, [CAM] * 6, scale=2.0, progress=False,
                                       nodes=searched, n_nodes=3)
    assert out[0][0].mean() > 0.95
    searched[0][:100] = np.stack([(own[:100] + 1) % 3, (own[:100] + 2) % 3], 1)  # the own node not searched
    out, _ = triangulation.triangulate(uv, [desc] * 6, poses, [CAM] * 6, scale=2.0, progress=False,
                                       nodes=searched, n_nodes=3)
    assert not out[0][0][:100].any() and out[0][0][100:].mean() > 0.95 and out[1][0].mean() > 0.95


def test_a_match_off_its_epipolar_line_gets_no_point():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 0.5, (200, 3))
    poses = ring(6)
    desc = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    uv = [project(points, p).astype(np.float32) for p in poses]
    for k in range(1, 6):  # keypoint 0 is somewhere else entirely in every other frame
        uv[k][0] = [20.0 + 90 * k, 400.0]
    out, _ = triangulation.triangulate(uv, [desc] * 6, poses, [CAM] * 6, scale=2.0, progress=False)
    assert not out[0][0][0]
    assert out[0][0][1:].mean() > 0.95


def test_widest_angle_is_the_widest_pair_of_rays():
    point = np.zeros(3)
    centres = np.array([[1.0, 0, 0], [0, 1.0, 0], [np.cos(0.1), np.sin(0.1), 0]])  # 90 deg apart, and one between
    assert triangulation.widest_angle(centres, point) == 90
    assert triangulation.widest_angle(centres[[0, 2]], point) == round(np.degrees(0.1))


def test_similarity_recovers_scale_rotation_and_shift():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    a = 0.4
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * 20)
    poses[:, :3, :3] = [look_at(np.zeros(3), d)[:3, :3] for d in rng.normal(size=(20, 3))]
    poses[:, :3, 3] = src
    moved = poses.copy()
    moved[:, :3, :3] = rot @ poses[:, :3, :3]
    moved[:, :3, 3] = 1.7 * src @ rot.T + [1.0, -2.0, 0.5]
    s, r, t = triangulation.similarity(poses, moved)
    assert s == pytest.approx(1.7) and np.allclose(r, rot) and np.allclose(t, [1.0, -2.0, 0.5])


def test_refining_noisy_poses_brings_the_points_nearer(monkeypatch):
    """Keypoints seen from the true poses, triangulated from poses given with 1 cm / 0.3 deg of noise each (as a
    tracker's): the bundle adjustment and alignment (``refine_and_align``) put the points nearer the truth than
    the given poses do, and in the given poses' frame."""
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.5, 0.5, (400, 3))
    true = np.concatenate([ring(24, arc=1.2), ring(24, radius=2.5, arc=1.2)])  # two arcs: centres spread in depth
    true[24:, 1, 3] += 0.6
    desc = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    uv = [project(points, p).astype(np.float32) for p in true]
    noisy = true.copy()
    for p in noisy:
        w = rng.normal(size=3)
        w *= np.radians(0.3) / np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        p[:3, :3] = (np.eye(3) + k + k @ k / 2) @ p[:3, :3]
        p[:3, 3] += rng.normal(scale=0.01 / np.sqrt(3), size=3)
    med = {}
    for refine in (False, True):
        monkeypatch.setattr(triangulation, "REFINE_POSES", refine)
        out, map_poses = triangulation.triangulate(uv, [desc] * len(true), noisy, [CAM] * len(true), scale=2.0,
                                                   progress=False)
        if not refine:
            np.testing.assert_array_equal(map_poses, noisy)  # nothing adjusted: the points agree with the given poses
        else:  # the cameras the points agree with: nearer the true ones than the given (noisy) ones are
            off = lambda p: np.median(np.linalg.norm(p[:, :3, 3] - true[:, :3, 3], axis=1))  # noqa: E731
            assert off(map_poses) < 0.6 * off(noisy), (off(map_poses), off(noisy))
        err = np.concatenate([np.linalg.norm(pts[v] - points[v], axis=1) for v, pts, _ in out])
        med[refine] = (float(np.median(err)), len(err))
    print(med)
    assert med[True][0] < 0.5 * med[False][0], med
    assert med[True][1] >= med[False][1] > 0.5 * 400 * len(true)


def test_parts_that_share_no_point_are_aligned_each_on_its_own(monkeypatch):
    """Two groups of frames that see different points (a capture in two pieces) float apart in the bundle
    adjustment; each is aligned on its own cameras, so both come out nearer the truth."""
    assert triangulation._components(5, [[0, 1], [3, 4], [1, 2]]).tolist() == [0, 0, 0, 3, 3]
    rng = np.random.default_rng(3)
    true = np.concatenate([ring(24, arc=1.2), ring(24, radius=2.5, arc=1.2)])
    true[24:, 1, 3] += 0.6
    far = true.copy()
    far[:, 0, 3] += 10.0  # the second piece, 10 m away, seeing its own points
    poses = np.concatenate([true, far])
    points = [rng.uniform(-0.5, 0.5, (300, 3)), rng.uniform(-0.5, 0.5, (300, 3)) + [10.0, 0, 0]]
    descs = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(2)]
    uv = [project(points[i // 48], p).astype(np.float32) for i, p in enumerate(poses)]
    noisy = poses.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.01, size=(len(poses), 3))
    med = {}
    for refine in (False, True):
        monkeypatch.setattr(triangulation, "REFINE_POSES", refine)
        out, _ = triangulation.triangulate(uv, [descs[i // 48] for i in range(96)], noisy, [CAM] * 96, scale=2.0,
                                           progress=False)
        med[refine] = [float(np.median(np.concatenate([np.linalg.norm(pts[v] - points[k][v], axis=1)
                                                       for v, pts, _ in out[48 * k:48 * (k + 1)]]))) for k in (0, 1)]
    assert all(r < 0.6 * f for r, f in zip(med[True], med[False])), med
