"""The bag of binary words (``pnp.vocabulary``): the tree's quantization against a brute-force descent,
the inverted file's scores against dense tf-idf vectors, and retrieval of a frame by its own descriptors."""

import numpy as np

from distillpose_jax.pnp.vocabulary import BowIndex, Vocabulary


def hamming(a, b):
    return np.unpackbits(a[:, None, :] ^ b[None, :, :], axis=2).sum(2)


def test_words_match_a_brute_force_descent_and_training_is_deterministic():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    v = Vocabulary.train(d)
    assert [c.shape for c in v.centers] == [(64, 32), (4096, 32)] and v.n_words == 4096
    words = v.words(d[:300])
    for i in range(300):
        node = 0
        for level in v.centers:
            kids = level[node * 64:(node + 1) * 64]
            node = node * 64 + int(np.argmin(hamming(d[i:i + 1], kids)[0]))
        assert words[i] == node
    again = Vocabulary.train(d)
    for a, b in zip(v.centers, again.centers):
        np.testing.assert_array_equal(a, b)


def test_scores_equal_the_dense_l1_score():
    """sum_w min(a_w, b_w) of L1-normalised tf-idf histograms, i.e. DBoW2's 1 - |a - b|_1 / 2."""
    rng = np.random.default_rng(1)
    n_words, offsets = 50, np.array([0, 30, 30, 90, 140])
    words = rng.integers(0, n_words, 140)
    index = BowIndex.build(words, offsets, n_words)
    hist = np.stack([np.bincount(words[a:b], minlength=n_words) for a, b in zip(offsets[:-1], offsets[1:])]).astype(float)
    idf = np.log(4 / np.maximum((hist > 0).sum(0), 1))
    dense = hist * idf
    dense /= np.maximum(dense.sum(1, keepdims=True), 1e-12)
    query = rng.integers(0, n_words, 40)
    v = np.bincount(query, minlength=n_words) * idf
    v /= v.sum()
    expected = np.minimum(dense, v[None]).sum(1)
    np.testing.assert_allclose(index.scores(query), expected, rtol=1e-5)
    np.testing.assert_allclose(expected, 1 - 0.5 * np.abs(dense - v[None]).sum(1) - 0.5 * (1 - dense.sum(1)), atol=1e-6)
    assert index.scores(np.zeros(0, np.int32)).tolist() == [0.0] * 4


def test_a_frame_retrieves_itself_among_others():
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (1000, 32), dtype=np.uint8) for _ in range(8)]  # enough for both levels
    d = np.concatenate(frames)
    v = Vocabulary.train(d)
    index = BowIndex.build(v.words(d), np.arange(0, 8001, 1000), v.n_words)
    for i, f in enumerate(frames):
        noisy = f.copy()
        flip = rng.random(noisy.shape) < 0.02  # a few bits differ, as between two views
        noisy[flip] ^= 1
        assert int(np.argmax(index.scores(v.words(noisy[:200])))) == i


def test_a_deeper_tree_for_a_large_database_and_words_a_chunk_at_a_time(monkeypatch):
    """``levels_for``: two levels for a room, three from ``SAMPLE_PER_WORD`` descriptors a word of the deeper tree
    on; a three-level tree (small branching here) descends like the brute force, and quantizing in chunks gives the
    words of quantizing at once."""
    from distillpose_jax.pnp import vocabulary

    limit = vocabulary.SAMPLE_PER_WORD * vocabulary.BRANCHING ** 3
    assert [vocabulary.levels_for(n) for n in (0, 900_000, limit - 1, limit, 40_000_000)] == [2, 2, 2, 3, 3]
    assert vocabulary.sample_size(64, 2) == vocabulary.SAMPLE and vocabulary.sample_size(64, 3) == limit
    rng = np.random.default_rng(1)
    d = rng.integers(0, 256, (5000, 32), dtype=np.uint8)
    v = Vocabulary.train(d, branching=6, levels=3)
    assert [c.shape for c in v.centers] == [(6, 32), (36, 32), (216, 32)] and v.n_words == 216
    words = v.words(d[:200])
    for i in range(200):
        node = 0
        for level in v.centers:
            node = node * 6 + int(np.argmin(hamming(d[i:i + 1], level[node * 6:(node + 1) * 6])[0]))
        assert words[i] == node
    monkeypatch.setattr(vocabulary, "CHUNK", 37)
    np.testing.assert_array_equal(v.words(d[:200]), words)


def test_k_majority_and_nearest_equal_a_slow_reference(monkeypatch):
    """The learning's counts by matrix product and its chunked nearest centre against masked means and one product
    of all rows: the same centres to the bit, empty centres (duplicate rows) redrawn from the same generator."""
    from distillpose_jax.pnp import vocabulary

    def reference(bits, k, rng):
        centers = bits[rng.choice(len(bits), k, replace=False)].copy()
        for _ in range(vocabulary.ITERATIONS):
            a = np.argmin(centers.sum(1)[None] - 2.0 * bits @ centers.T, axis=1)
            for j in range(k):
                members = bits[a == j]
                centers[j] = members.mean(0) > 0.5 if len(members) else bits[rng.integers(len(bits))]
        return centers

    rng = np.random.default_rng(3)
    for n, k in [(700, 16), (90, 64)]:
        d = rng.integers(0, 256, (n, 32), dtype=np.uint8)
        d[: n // 3] = d[0]  # a third identical: several centres start on the same row and empty
        bits = np.unpackbits(d, axis=1).astype(np.float32)
        monkeypatch.setattr(vocabulary, "NEAREST_ROWS", 37)
        got = vocabulary._k_majority(bits, k, np.random.default_rng(5))
        np.testing.assert_array_equal(got, reference(bits, k, np.random.default_rng(5)))
        np.testing.assert_array_equal(vocabulary._nearest(bits, got), np.argmin(hamming(d, np.packbits(got.astype(np.uint8), axis=1)), axis=1))


def test_words_on_threads_equal_words_on_one(monkeypatch):
    from distillpose_jax.pnp import vocabulary

    rng = np.random.default_rng(4)
    d = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    v = Vocabulary.train(d)
    one = v.words(d)
    monkeypatch.setattr(vocabulary, "CHUNK", 101)
    np.testing.assert_array_equal(v.words(d, threads=3), one)


def test_top_nodes_are_the_nearest_first_level_nodes_and_the_first_is_the_words_own():
    rng = np.random.default_rng(6)
    d = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    v = Vocabulary.train(d)
    top = v.top_nodes(d[:400], 2)
    np.testing.assert_array_equal(top[:, 0], v.words(d[:400]) // (v.n_words // v.branching))
    dist = hamming(d[:400], v.centers[0])
    np.testing.assert_array_equal(top, np.argsort(dist, axis=1, kind="stable")[:, :2])
