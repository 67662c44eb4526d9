"""The numpy pose arithmetic against its JAX twins in ``geometry``."""

import numpy as np

from distillpose_jax import geometry, poses


def test_pose_score_weighs_ten_centimetres_like_ten_degrees():
    assert poses.pose_score(0.1, 0.0) == poses.pose_score(0.0, 10.0) == 1.0
    np.testing.assert_allclose(poses.pose_score(np.array([0.05, 0.2]), np.array([5.0, 0.0])), [1.0, 2.0])


def test_rotations_match_the_jax_twins():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rvec = rng.normal(size=3)
        q = poses.quaternion_of_rotation_vector(rvec)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(poses.rotation_of_quaternion(q), np.asarray(geometry.quat_to_rotmat(q)), atol=1e-6)
        np.testing.assert_allclose(poses.rotation_of_quaternion(-q), poses.rotation_of_quaternion(q), atol=1e-12)
    np.testing.assert_allclose(poses.quaternion_of_rotation_vector(np.zeros(3)), [1, 0, 0, 0])


def test_pose_errors_match_the_jax_twins_row_by_row_and_against_one_pose():
    rng = np.random.default_rng(1)
    t, t_true = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    q, q_true = (a / np.linalg.norm(a, axis=1, keepdims=True) for a in rng.normal(size=(2, 50, 4)))
    e_t, e_r = poses.pose_errors(t, q, t_true, q_true)
    assert e_t.dtype == e_r.dtype == np.float64 and e_t.shape == e_r.shape == (50,)
    np.testing.assert_allclose(e_t, np.asarray(geometry.translation_error(t, t_true)), rtol=1e-6)
    np.testing.assert_allclose(e_r, np.asarray(geometry.rotation_error_deg(q, q_true)), atol=1e-3)
    one_t, one_r = poses.pose_errors(t, q, t_true[0], q_true[0])  # one true pose against every row
    np.testing.assert_allclose(one_t, np.linalg.norm(t - t_true[0], axis=1))
    np.testing.assert_allclose(one_r, np.asarray(geometry.rotation_error_deg(q, np.tile(q_true[0], (50, 1)))), atol=1e-3)
    assert poses.pose_errors(t[:1], -q[:1], t[:1], q[:1])[1][0] < 1e-5  # q and -q: one orientation
