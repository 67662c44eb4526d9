import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from distillpose_jax import geometry

unit = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.asarray(v) / np.linalg.norm(v))
vec3 = st.lists(st.floats(-5, 5, allow_nan=False), min_size=3, max_size=3).map(np.asarray)
FAST = settings(max_examples=40, deadline=None)


def close(a, b, atol=1e-5):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=atol)


def same_rotation(q1, q2, atol=1e-5):
    # Up to sign: w >= 0 leaves q and -q both canonical when w == 0.
    q1, q2 = np.asarray(q1), np.asarray(q2)
    assert min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < atol, (q1, q2)


@FAST
@given(unit, unit, unit)
def test_hamilton_product_group_laws(a, b, c):
    close(geometry.quat_mul(geometry.quat_mul(a, b), c), geometry.quat_mul(a, geometry.quat_mul(b, c)))
    close(geometry.quat_mul(a, [1, 0, 0, 0]), a)
    close(geometry.quat_mul(a, geometry.quat_conj(a)), [1, 0, 0, 0])
    close(np.linalg.norm(geometry.quat_mul(a, b)), 1.0)
    # Rotation matrices compose like the quaternions they come from.
    close(geometry.quat_to_rotmat(geometry.quat_mul(a, b)), geometry.quat_to_rotmat(a) @ geometry.quat_to_rotmat(b))


@FAST
@given(unit)
def test_rotmat_round_trip_and_scipy(q):
    r = geometry.quat_to_rotmat(q)
    ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy is scalar-last
    close(r, ref)
    back = geometry.rotmat_to_quat(r)
    assert back[0] >= 0
    same_rotation(back, q)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 1], [0.3, -0.2, 0.9]])
def test_rotmat_to_quat_at_180_degrees(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    r = Rotation.from_rotvec(np.pi * axis).as_matrix()
    q = geometry.rotmat_to_quat(r)
    close(geometry.quat_to_rotmat(q), r)
    close(np.abs(q[1:]), np.abs(axis))
    close(q[0], 0.0)


def test_rotmat_to_quat_batched_against_scipy():
    rots = Rotation.random(500, random_state=0)
    q = np.asarray(geometry.rotmat_to_quat(rots.as_matrix()))
    ref = rots.as_quat()[:, [3, 0, 1, 2]]
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    close(q, ref, 1e-5)


@FAST
@given(vec3, unit, vec3, unit, st.sampled_from(geometry.FRAMES))
def test_compose_inverts_relative_and_swap_identity(t_a, q_a, t_b, q_b, frame):
    t_rel, q_rel = geometry.relative_pose(t_a, q_a, t_b, q_b, frame=frame)
    assert q_rel[0] >= 0
    t, q = geometry.compose_pose(t_a, q_a, t_rel, q_rel, frame=frame)
    close(t, t_b, 1e-4)
    same_rotation(q, q_b)
    # Swapping the images inverts the label exactly.
    t_sw, q_sw = geometry.relative_pose(t_b, q_b, t_a, q_a, frame=frame)
    t_inv, q_inv = geometry.invert_relative_pose(t_rel, q_rel, frame=frame)
    close(t_sw, t_inv, 1e-4)
    same_rotation(q_sw, q_inv)


def test_world_frame_swap_is_negation_and_conjugate():
    q_a = Rotation.random(random_state=1).as_quat()[[3, 0, 1, 2]]
    q_b = Rotation.random(random_state=2).as_quat()[[3, 0, 1, 2]]
    t_rel, q_rel = geometry.relative_pose([0, 1, 2.0], q_a, [1, -1, 0.5], q_b)
    close(t_rel, [1, -2, -1.5])
    t_sw, q_sw = geometry.relative_pose([1, -1, 0.5], q_b, [0, 1, 2.0], q_a)
    close(t_sw, -np.asarray(t_rel))
    same_rotation(q_sw, geometry.quat_conj(q_rel))


def test_camera_frame_translation_is_in_database_camera():
    # Database camera rotated 90 degrees about z: world +x is its -y axis.
    q_db = Rotation.from_euler("z", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    t_rel, _ = geometry.relative_pose([0, 0, 0.0], q_db, [1, 0, 0.0], q_db, frame="camera")
    close(t_rel, [0, -1, 0])
    with pytest.raises(ValueError, match="frame"):
        geometry.relative_pose([0, 0, 0.0], q_db, [1, 0, 0.0], q_db, frame="cam")


def test_errors_and_angular_distance():
    q0 = np.array([1.0, 0, 0, 0])
    q90 = Rotation.from_euler("y", 90, degrees=True).as_quat()[[3, 0, 1, 2]]
    close(geometry.rotation_error_deg(q0, q90), 90.0, 1e-3)
    close(geometry.rotation_error_deg(q90, -q90), 0.0, 1e-2)  # sign-agnostic
    close(geometry.angular_distance(q0, q90), 0.5, 1e-5)
    q180 = np.array([0.0, 0, 0, 1])
    close(geometry.angular_distance(q0, q180), 1.0, 1e-5)
    close(geometry.translation_error([[0, 0, 0], [1, 1, 1]], [[3, 4, 0], [1, 1, 1]]), [5, 0])


def test_mean_pose_against_scipy_rotation_mean():
    rng = np.random.default_rng(4)
    centre = Rotation.random(random_state=5)
    rots = [centre * Rotation.from_rotvec(rng.normal(scale=0.1, size=3)) for _ in range(5)]
    q = np.stack([r.as_quat()[[3, 0, 1, 2]] for r in rots])
    q[1] *= -1  # the other hemisphere: the same rotation
    t = rng.normal(size=(5, 3))
    t_m, q_m = geometry.mean_pose(t, q)
    close(t_m, t.mean(0))
    ref = Rotation.concatenate(rots).mean()  # scipy: the same chordal L2 mean
    same_rotation(q_m, ref.as_quat()[[3, 0, 1, 2]], 1e-5)
    assert np.asarray(q_m)[0] >= 0
    # one member: itself; two: the slerp midpoint; batched leading axes
    same_rotation(geometry.mean_pose(t[:1], q[:1])[1], q[0])
    a, b = Rotation.from_euler("z", 10, degrees=True), Rotation.from_euler("z", 30, degrees=True)
    qa, qb = a.as_quat()[[3, 0, 1, 2]], b.as_quat()[[3, 0, 1, 2]]
    same_rotation(geometry.mean_pose(np.zeros((2, 3)), np.stack([qa, qb]))[1],
                  Rotation.from_euler("z", 20, degrees=True).as_quat()[[3, 0, 1, 2]])
    tb, qb2 = geometry.mean_pose(np.zeros((7, 3, 3)), np.broadcast_to(q[:3], (7, 3, 4)))
    assert tb.shape == (7, 3) and qb2.shape == (7, 4)


def test_pose_matrix_round_trip():
    rot = Rotation.random(8, random_state=3)
    t = np.random.default_rng(0).normal(size=(8, 3))
    q = rot.as_quat()[:, [3, 0, 1, 2]]
    pose = geometry.tq_to_pose(t, q)
    close(np.asarray(pose)[:, :3, :3], rot.as_matrix())
    t2, q2 = geometry.pose_to_tq(pose)
    close(t2, t)
    for a, b in zip(np.asarray(q2), q):
        same_rotation(a, b)


# ---------------------------------------------------------------- frustum overlap

def slow_overlap(depth, pose_a, pose_b, K, size, stride):
    """Per-pixel loop: the reference the vectorised version must match."""
    Kinv = np.linalg.inv(K)
    n_valid = n_in = 0
    for v in range(0, depth.shape[0], stride):
        for u in range(0, depth.shape[1], stride):
            d = depth[v, u]
            if not (np.isfinite(d) and d > 0):
                continue
            n_valid += 1
            x_world = pose_a[:3, :3] @ (d * Kinv @ np.array([u, v, 1.0])) + pose_a[:3, 3]
            x_b = pose_b[:3, :3].T @ (x_world - pose_b[:3, 3])
            if x_b[2] <= 1e-6:
                continue
            p = K @ x_b
            pu, pv = p[0] / p[2], p[1] / p[2]
            if -0.5 <= pu < size[0] - 0.5 and -0.5 <= pv < size[1] - 0.5:
                n_in += 1
    return n_in / max(n_valid, 1)


@pytest.fixture(scope="module")
def redkitchen(sample_root):
    from distillpose_jax.data import load_scene

    return load_scene(sample_root, "redkitchen")


def test_overlap_real_frames_against_slow_reference(redkitchen):
    from distillpose_jax.data import load_depth

    frames = redkitchen.train + redkitchen.test
    K, size = redkitchen.intrinsics.K, redkitchen.intrinsics.image_size
    pairs = [(0, 1), (1, 0), (0, 5), (3, 10), (14, 2), (7, 19)]
    got, want = [], []
    for a, b in pairs:
        depth = load_depth(frames[a].depth_path)
        got.append(float(geometry.frustum_overlap(depth, frames[a].pose, frames[b].pose, K, size, stride=16)))
        want.append(slow_overlap(depth.astype(np.float64), frames[a].pose, frames[b].pose, K, size, 16))
    np.testing.assert_allclose(got, want, atol=3e-3)
    assert max(want) > 0.3 and min(want) < max(want)  # the cases are not all trivial


def test_overlap_batched_matches_single(redkitchen):
    from distillpose_jax.data import load_depth

    frames = redkitchen.train
    K, size = redkitchen.intrinsics.K, redkitchen.intrinsics.image_size
    depth = load_depth(frames[0].depth_path)
    poses_b = np.stack([f.pose for f in frames[:5]])
    batched = np.asarray(geometry.frustum_overlap(depth, frames[0].pose, poses_b, K, size, stride=16))
    single = [float(geometry.frustum_overlap(depth, frames[0].pose, p, K, size, stride=16)) for p in poses_b]
    close(batched, single, 1e-6)
    assert batched[0] > 0.999  # a frame with itself


def test_overlap_self_and_turned_around(redkitchen):
    from distillpose_jax.data import load_depth

    f = redkitchen.train[3]
    depth = load_depth(f.depth_path)
    K, size = redkitchen.intrinsics.K, redkitchen.intrinsics.image_size
    assert float(geometry.frustum_overlap(depth, f.pose, f.pose, K, size, stride=4)) > 0.999
    turned = f.pose.copy()
    turned[:3, :3] = f.pose[:3, :3] @ Rotation.from_euler("y", 180, degrees=True).as_matrix()
    assert float(geometry.frustum_overlap(depth, f.pose, turned, K, size, stride=4)) == 0.0
    assert float(geometry.frustum_overlap(np.zeros_like(depth), f.pose, f.pose, K, size)) == 0.0  # no valid depth
