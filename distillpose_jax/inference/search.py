"""Exact L2 nearest-neighbour search over database descriptors, in matrix-product form."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def squared_distances(f_q, desc, desc_sq_norms, f_sq=None):
    """(Q, N) squared L2 distances in matrix-product form: ||f - d||^2 = ||f||^2 - 2 f.d + ||d||^2."""
    f_sq = jnp.sum(f_q * f_q, -1) if f_sq is None else f_sq
    return f_sq[:, None] - 2.0 * f_q @ desc.T + desc_sq_norms[None]


def nearest_neighbours(f_q, desc, desc_sq_norms, k: int = 1):
    """Exact L2 k-NN over ``squared_distances``."""
    d2 = squared_distances(f_q, desc, desc_sq_norms)
    if k == 1:
        idx = jnp.argmin(d2, axis=-1)[:, None]
    else:
        idx = jax.lax.top_k(-d2, k)[1]
    dist = jnp.sqrt(jnp.maximum(jnp.take_along_axis(d2, idx, -1), 0.0))
    return idx, dist


SEARCH_BLOCK_ENTRIES = 1 << 24  # query x database distances held at once (64 MiB of float32)


def search_chunk(num_queries: int, block_entries: int = SEARCH_BLOCK_ENTRIES, min_chunk: int = 4096) -> int:
    """Database rows per block so that (queries, rows) distances stay within ``block_entries``.

    Many queries against a large database are faster in blocks than as one (queries, N) product, and
    memory stays bounded; one query is insensitive to the block size (docs/benchmarks.md).
    """
    return max(min_chunk, block_entries // max(int(num_queries), 1))


def nearest_neighbours_chunked(f_q, desc, desc_sq_norms, chunk: int | None = None):
    """Exact 1-NN over a large database in blocks of ``chunk`` rows, so memory stays at (queries, chunk).

    ``chunk`` defaults to ``search_chunk(len(f_q))``. Returns (index (Q,), distance (Q,)); ties go to the
    lowest index, as with a single argmin.
    """
    return _nearest_chunked(f_q, desc, desc_sq_norms, chunk or search_chunk(f_q.shape[0]))


@functools.partial(jax.jit, static_argnames=("chunk",))
def _nearest_chunked(f_q, desc, desc_sq_norms, chunk: int):
    n = desc.shape[0]
    if n <= chunk:
        idx, dist = nearest_neighbours(f_q, desc, desc_sq_norms, 1)
        return idx[:, 0], dist[:, 0]
    f_sq = jnp.sum(f_q * f_q, -1)

    def update(carry, d, s, offset):
        best_d, best_i = carry
        d2 = squared_distances(f_q, d, s, f_sq)
        i = jnp.argmin(d2, -1)
        v = jnp.take_along_axis(d2, i[:, None], -1)[:, 0]
        better = v < best_d  # strict: an earlier block keeps a tie
        return jnp.where(better, v, best_d), jnp.where(better, i + offset, best_i)

    # Slices in place: padding the database to whole blocks would copy all of it on every call.
    def block(k, carry):
        start = k * chunk
        return update(carry, jax.lax.dynamic_slice_in_dim(desc, start, chunk),
                      jax.lax.dynamic_slice_in_dim(desc_sq_norms, start, chunk), start)

    n_full = n // chunk
    carry = (jnp.full(f_q.shape[:1], jnp.inf), jnp.zeros(f_q.shape[:1], jnp.int32))
    carry = jax.lax.fori_loop(0, n_full, block, carry)
    if n > n_full * chunk:
        start = n_full * chunk
        carry = update(carry, desc[start:], desc_sq_norms[start:], start)
    best_d, best_i = carry
    return best_i, jnp.sqrt(jnp.maximum(best_d, 0.0))

