"""The paper's losses. Each is a pure jnp function over a batch, returning a scalar mean.

Every loss takes an optional ``mask`` (batch,) so padded batches average only
over real examples. Label quaternions are canonical (w >= 0); predicted
quaternions are normalised before use. ``beta`` weights the quaternion term of
the pose loss; the homoscedastic log-variances ``s`` are a different thing
(learnable, see ``homoscedastic``).

| name | equation (paper) | pairs |
| --- | --- | --- |
| PL  | ||t_hat - t||_1 + beta ||q_hat - q||_1 (summed over stages in pretraining) | NN-Net pairs / easy |
| PA  | || alpha_hat - alpha ||_1 | easy, medium |
| PF  | || d1_hat - d1 ||_1 + || d2_hat - d2 ||_1 | easy, medium, hard |
| EA  | || alpha - ||phi(a) - phi(b)||_2 ||_1 | easy, medium |
| EF  | || d1 - ||phi(a) - phi(b)||_2 ||_1 + || d2 - ||phi(a) - phi(b)||_2 ||_1 | easy, medium, hard |
| ATL | [m + ||phi(a) - phi(e)||_2 - ||phi(a) - phi(m)||_2]_+ | anchor, easy, medium |
| FTL | [m + ||phi(a) - phi(e)||_2 - ||phi(a) - phi(h)||_2]_+ | anchor, easy, hard |
| H   | L_a exp(-s_a) + s_a + L_b exp(-s_b) + s_b | - |
"""

from __future__ import annotations

import jax.numpy as jnp

from distillpose_jax.geometry import quat_normalize


def masked_mean(x, mask=None):
    """Mean of per-example values ``x`` (batch,) over ``mask`` (all when None)."""
    if mask is None:
        return jnp.mean(x)
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def embedding_distance(f_a, f_b, eps: float = 1e-12):
    """||phi(a) - phi(b)||_2 with a finite gradient at 0."""
    return jnp.sqrt(jnp.sum(jnp.square(f_a - f_b), axis=-1) + eps)


def pose_loss(t_hat, q_hat, t, q, beta: float = 1.0, mask=None):
    """L_PL for one head: ||t_hat - t||_1 + beta ||q_hat / |q_hat| - q||_1, batch mean."""
    per = jnp.sum(jnp.abs(t_hat - t), -1) + beta * jnp.sum(jnp.abs(quat_normalize(q_hat) - q), -1)
    return masked_mean(per, mask)


def predicted_angle_loss(alpha_hat, alpha, mask=None):
    """L_PA = || alpha_hat - alpha ||_1, alpha = 2 acos(|q_a . q_b|) / pi."""
    return masked_mean(jnp.abs(alpha_hat.reshape(alpha.shape) - alpha), mask)


def predicted_frustum_loss(d_hat, d1, d2, mask=None):
    """L_PF = || d1_hat - d1 ||_1 + || d2_hat - d2 ||_1; ``d_hat`` is (batch, 2)."""
    return masked_mean(jnp.abs(d_hat[..., 0] - d1) + jnp.abs(d_hat[..., 1] - d2), mask)


def enforced_angle_loss(f_a, f_b, alpha, mask=None):
    """L_EA = || alpha - ||phi(a) - phi(b)||_2 ||_1."""
    return masked_mean(jnp.abs(alpha - embedding_distance(f_a, f_b)), mask)


def enforced_frustum_loss(f_a, f_b, d1, d2, mask=None):
    """L_EF = || d1 - ||phi(a) - phi(b)||_2 ||_1 + || d2 - ||phi(a) - phi(b)||_2 ||_1."""
    dist = embedding_distance(f_a, f_b)
    return masked_mean(jnp.abs(d1 - dist) + jnp.abs(d2 - dist), mask)


def triplet_loss(f_anchor, f_pos, f_neg, margin: float, mask=None):
    """L_TL = [m + ||phi(a) - phi(pos)||_2 - ||phi(a) - phi(neg)||_2]_+ (ATL: pos easy, neg medium; FTL: neg hard)."""
    per = jnp.maximum(margin + embedding_distance(f_anchor, f_pos) - embedding_distance(f_anchor, f_neg), 0.0)
    return masked_mean(per, mask)


def homoscedastic(losses, log_vars):
    """Kendall et al.'s weighting: sum_k L_k exp(-s_k) + s_k, with learnable log-variances s_k.

    The paper's L_{PL+PF+H} = L_PL / exp(beta_hat) + beta_hat + L_PF / exp(gamma_hat) + gamma_hat.
    """
    return sum(l * jnp.exp(-s) + s for l, s in zip(losses, log_vars))
