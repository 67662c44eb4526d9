import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from distillpose_jax import losses


def test_pose_loss_by_hand():
    t_hat = jnp.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    t = jnp.array([[1.5, 2.0, 2.0], [1.0, -1.0, 0.0]])
    q_hat = jnp.array([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 3.0]])  # normalised to (1,0,0,0) and (0,0,0,1)
    q = jnp.array([[1.0, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, 0.8]])
    # example 0: |t| = 0.5 + 0 + 1 = 1.5, |q| = 0; example 1: |t| = 2, |q| = 0.6 + 0.2 = 0.8
    beta = 2.0
    np.testing.assert_allclose(losses.pose_loss(t_hat, q_hat, t, q, beta), ((1.5 + 0) + (2 + beta * 0.8)) / 2, rtol=1e-6)
    np.testing.assert_allclose(losses.pose_loss(t_hat, q_hat, t, q, beta, mask=jnp.array([1, 0])), 1.5, rtol=1e-6)


def test_aux_losses_by_hand():
    f_a = jnp.array([[0.0, 0.0], [1.0, 1.0]])
    f_b = jnp.array([[3.0, 4.0], [1.0, 1.0]])  # distances 5 and 0
    alpha = jnp.array([0.5, 0.25])
    np.testing.assert_allclose(losses.enforced_angle_loss(f_a, f_b, alpha), (4.5 + 0.25) / 2, rtol=1e-5)
    d1, d2 = jnp.array([0.2, 0.4]), jnp.array([0.6, 0.1])
    np.testing.assert_allclose(losses.enforced_frustum_loss(f_a, f_b, d1, d2), ((4.8 + 4.4) + (0.4 + 0.1)) / 2, rtol=1e-5)
    np.testing.assert_allclose(losses.predicted_angle_loss(jnp.array([[0.4], [0.5]]), alpha), (0.1 + 0.25) / 2, rtol=1e-5)
    np.testing.assert_allclose(losses.predicted_frustum_loss(jnp.array([[0.0, 1.0], [0.4, 0.4]]), d1, d2),
                               ((0.2 + 0.4) + (0.0 + 0.3)) / 2, rtol=1e-5)
    f_pos = jnp.array([[1.0, 0.0], [1.0, 2.0]])  # distances to anchor 1, 1
    f_neg = jnp.array([[0.0, 3.0], [1.0, 1.5]])  # 3, 0.5
    # margin 0.5: [0.5 + 1 - 3]_+ = 0, [0.5 + 1 - 0.5]_+ = 1
    np.testing.assert_allclose(losses.triplet_loss(f_a, f_pos, f_neg, 0.5), 0.5, rtol=1e-5)


def test_homoscedastic_by_hand_and_direction():
    np.testing.assert_allclose(losses.homoscedastic([2.0, 3.0], [0.0, jnp.log(3.0)]), 2.0 + 1.0 + jnp.log(3.0), rtol=1e-6)
    # dH/ds = 1 - L exp(-s): a loss larger than exp(s) pushes s up (down-weights it), a small one pushes s down.
    g = jax.grad(lambda s: losses.homoscedastic([jnp.array(10.0), jnp.array(0.1)], s))(jnp.zeros(2))
    assert g[0] < 0 and g[1] > 0
    s = jnp.zeros(2)
    for _ in range(200):
        s = s - 0.1 * jax.grad(lambda s: losses.homoscedastic([jnp.array(10.0), jnp.array(0.1)], s))(s)
    np.testing.assert_allclose(s, [np.log(10.0), np.log(0.1)], atol=0.05)  # optimum s = log L


def _finite_difference_check(f, x, eps=1e-3):
    g = np.asarray(jax.grad(f)(x))
    x = np.asarray(x, np.float64)
    num = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = eps
        num[i] = (float(f(jnp.asarray(x + e, jnp.float32))) - float(f(jnp.asarray(x - e, jnp.float32)))) / (2 * eps)
    np.testing.assert_allclose(g, num, atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize("name", ["PL", "PA", "PF", "EA", "EF", "TL", "H"])
def test_gradients_match_finite_differences(name):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)
    t = jnp.asarray(rng.normal(size=(3, 3)), jnp.float32)
    q = jnp.asarray(np.abs(rng.normal(size=(3, 4))), jnp.float32)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    other = jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)
    a = jnp.asarray(rng.uniform(size=3), jnp.float32)
    fns = {
        "PL": lambda v: losses.pose_loss(v[:, :3] * 2.0, v + 0.3, t, q, beta=3.0),
        "PA": lambda v: losses.predicted_angle_loss(v[:, :1], a),
        "PF": lambda v: losses.predicted_frustum_loss(v[:, :2], a, 1 - a),
        "EA": lambda v: losses.enforced_angle_loss(v, other, a * 10),
        "EF": lambda v: losses.enforced_frustum_loss(v, other, a * 10, a * 5),
        "TL": lambda v: losses.triplet_loss(v, other, other * 0.5, 1.0),
        "H": lambda v: losses.homoscedastic([jnp.sum(v[0] ** 2), jnp.sum(v[1] ** 2)], [v[2, 0], v[2, 1]]),
    }
    _finite_difference_check(fns[name], x)


def test_embedding_distance_gradient_finite_at_zero():
    g = jax.grad(lambda f: losses.enforced_angle_loss(f, f, jnp.array([0.5])))(jnp.ones((1, 4)))
    assert np.all(np.isfinite(g))


class JitVariants(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_losses_jit_and_eager_agree(self):
        rng = np.random.default_rng(1)
        f = [jnp.asarray(rng.normal(size=(5, 8)), jnp.float32) for _ in range(3)]
        a = jnp.asarray(rng.uniform(size=5), jnp.float32)
        mask = jnp.array([1, 1, 0, 1, 0])

        @self.variant
        def all_losses(f0, f1, f2, a, mask):
            return jnp.stack([
                losses.enforced_angle_loss(f0, f1, a, mask), losses.enforced_frustum_loss(f0, f1, a, 1 - a, mask),
                losses.triplet_loss(f0, f1, f2, 0.3, mask), losses.predicted_angle_loss(f0[:, :1], a, mask),
                losses.pose_loss(f0[:, :3], f0[:, 3:7], f1[:, :3], f1[:, 3:7] / jnp.linalg.norm(f1[:, 3:7], axis=-1, keepdims=True)),
                losses.homoscedastic([a[0], a[1]], [a[2], a[3]]),
            ])

        got = all_losses(*f, a, mask)
        # Every entry against numpy written out independently (masked means over rows 0, 1, 3).
        f0, f1, f2, av = (np.asarray(x, np.float64) for x in (*f, a))
        rows = [0, 1, 3]
        d01, d02 = np.linalg.norm(f0 - f1, axis=-1), np.linalg.norm(f0 - f2, axis=-1)
        q1 = f1[:, 3:7] / np.linalg.norm(f1[:, 3:7], axis=-1, keepdims=True)
        q0 = f0[:, 3:7] / np.linalg.norm(f0[:, 3:7], axis=-1, keepdims=True)
        want = np.array([
            np.mean(np.abs(av - d01)[rows]),
            np.mean((np.abs(av - d01) + np.abs(1 - av - d01))[rows]),
            np.mean(np.maximum(0.3 + d01 - d02, 0)[rows]),
            np.mean(np.abs(f0[:, 0] - av)[rows]),
            np.mean(np.abs(f0[:, :3] - f1[:, :3]).sum(-1) + np.abs(q0 - q1).sum(-1)),
            av[0] * np.exp(-av[2]) + av[2] + av[1] * np.exp(-av[3]) + av[3],
        ])
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
