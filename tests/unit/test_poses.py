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
