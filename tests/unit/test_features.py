"""ORB keypoints and matching (``pnp.features``): node-restricted matching and matching by projection against
slow references, and images too small for ORB's patch."""

import numpy as np
import pytest

from distillpose_jax.pnp import features


def reference_node_matches(dq, nq, dd, nd, ratio):
    out = []
    for i in range(len(dq)):
        cand = np.flatnonzero(np.isin(nd, nq[i]))  # nq[i]: one node, or several searched together
        if len(cand) < 2:
            continue
        dist = np.unpackbits(dq[i][None] ^ dd[cand], axis=1).sum(1)
        order = np.argsort(dist, kind="stable")
        if dist[order[0]] < ratio * dist[order[1]]:
            out.append((i, int(cand[order[0]])))
    return np.array(out, np.int64).reshape(-1, 2)


def test_node_matches_equal_a_slow_reference_frame_by_frame():
    rng = np.random.default_rng(0)
    sizes = [400, 1, 0, 250, 3]  # a frame with one descriptor and one with none: never matched
    dd = rng.integers(0, 256, (sum(sizes), 32), dtype=np.uint8)
    src = np.concatenate([rng.permutation(400)[:250], 401 + rng.permutation(250)[:100]])
    dq = dd[src].copy()
    dq[rng.random(dq.shape) < 0.05] ^= 0xFF  # noisy copies of database descriptors of frames 0 and 3
    dq = np.concatenate([dq, rng.integers(0, 256, (50, 32), dtype=np.uint8)])
    nd = rng.integers(0, 6, len(dd))
    nq = np.concatenate([np.where(rng.random(len(src)) < 0.8, nd[src], rng.integers(0, 6, len(src))),
                         rng.integers(0, 6, 50)])  # most copies in their original's node
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    table = features.NodeTable.build(dd, nd, offsets, 6)
    frames = [3, 0, 1, 2, 4, 0]  # any order, repeats included
    got = features.node_matches(dq, nq, table, frames, 0.8)
    assert len(got) == len(frames)
    for j, m in zip(frames, got):
        a, b = offsets[j], offsets[j + 1]
        want = reference_node_matches(dq, nq, dd[a:b], nd[a:b], 0.8)
        np.testing.assert_array_equal(m, want)  # the same pairs in the same (query) order
    assert len(got[0]) > 20 and len(got[1]) > 20 and len(got[2]) == len(got[3]) == 0
    # one node for all: the same as brute-force ratio matching
    one = features.node_matches(dq, np.zeros(len(dq), int), features.NodeTable.build(dd[:400], np.zeros(400, int),
                                                                                      [0, 400], 1), [0], 0.8)[0]
    assert set(map(tuple, one)) == set(map(tuple, features.ratio_matches(dq, dd[:400], 0.8)))


def test_node_matches_over_two_nodes_equal_a_slow_reference():
    """Each query descriptor searching its two nodes (as the triangulation's pair matching does): Lowe's test over
    the union of both nodes' descriptors, the same pairs as the slow reference, and more than one node finds."""
    rng = np.random.default_rng(5)
    dd = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    src = rng.permutation(300)[:200]
    dq = dd[src].copy()
    dq[rng.random(dq.shape) < 0.05] ^= 0xFF
    nd = rng.integers(0, 8, 500)
    other = (nd[src] + rng.integers(1, 8, 200)) % 8  # a second node, never the first
    nq = np.where(rng.random(200) < 0.5, nd[src], other)  # half the copies' own node is only the second
    two = np.stack([nq, np.where(nq == nd[src], other, nd[src])], 1)
    table = features.NodeTable.build(dd, nd, [0, 300, 500], 8)
    got = features.node_matches(dq, two, table, [0, 1], 0.8)
    for j, m in zip([0, 1], got):
        a, b = [0, 300, 500][j], [0, 300, 500][j + 1]
        np.testing.assert_array_equal(m, reference_node_matches(dq, two, dd[a:b], nd[a:b], 0.8))
    one = features.node_matches(dq, two[:, 0], table, [0], 0.8)[0]
    assert len(got[0]) > len(one) + 50


def test_ratio_matches_equal_a_slow_reference():
    """Brute force with Lowe's test, in query order: near copies of database descriptors pass, random ones and
    exact ties (two equal database descriptors) do not."""
    rng = np.random.default_rng(1)
    dd = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    dd[1] = dd[0]  # a tie for the nearest: the test refuses it
    src = rng.integers(0, 300, 120)
    dq = dd[src] ^ (rng.random((120, 32)) < 0.03).astype(np.uint8) * rng.integers(1, 256, (120, 32), dtype=np.uint8)
    dq = np.concatenate([dq, rng.integers(0, 256, (40, 32), dtype=np.uint8), dd[:1]])
    got = features.ratio_matches(dq, dd, 0.8)
    np.testing.assert_array_equal(got, reference_node_matches(dq, np.zeros(len(dq), int), dd, np.zeros(len(dd), int), 0.8))
    assert got.dtype == np.int64 and 60 < len(got) < 161 and len(dq) - 1 not in got[:, 0]


def test_node_matches_refuses_nodes_outside_the_table():
    dd = np.zeros((4, 32), np.uint8)
    table = features.NodeTable.build(dd, np.zeros(4, int), [0, 4], 2)
    with pytest.raises(ValueError, match=r"node_matches: 3 query descriptors need as many nodes in \[0, 2\)"):
        features.node_matches(np.zeros((3, 32), np.uint8), np.array([0, 1, 2]), table, [0])
    assert [len(m) for m in features.node_matches(None, np.zeros(0, int), table, [0, 0])] == [0, 0]


def reference_projection_matches(uv_q, dq, uv_p, dp, radius, max_hamming):
    """Every (point, keypoint) pair within the radius and the Hamming bound; each point its nearest keypoint (ties:
    the lower keypoint), then each keypoint its nearest point (ties: the lower point)."""
    d2 = ((uv_p[:, None, :].astype(np.float64) - uv_q[None].astype(np.float64)) ** 2).sum(-1)
    best = {}
    for p, q in zip(*np.nonzero(d2 <= radius * radius)):
        h = int(np.unpackbits(dq[q] ^ dp[p]).sum())
        if h <= max_hamming and (p not in best or (h, q) < best[p]):
            best[p] = (h, q)
    by_q = {}
    for p, (h, q) in best.items():
        if q not in by_q or (h, p) < by_q[q]:
            by_q[q] = (h, p)
    return {(int(q), int(p)) for q, (h, p) in by_q.items()}


@pytest.mark.parametrize("radius, max_hamming", [(10.0, 100), (3.0, 64), (25.0, 256)])
def test_projection_matches_equal_a_slow_reference(radius, max_hamming):
    """Keypoints clustered as ORB's are, points projected near noisy copies of some of them (and others far from
    any), duplicated descriptors for ties: the same one-to-one pairs as the brute-force reference."""
    rng = np.random.default_rng(int(radius))
    centres = rng.uniform([0, 0], [640, 480], (30, 2))
    uv_q = (centres[rng.integers(0, 30, 1500)] + rng.normal(0, 15, (1500, 2))).astype(np.float32)
    dq = rng.integers(0, 256, (1500, 32), dtype=np.uint8)
    dq[1::7] = dq[::7][: len(dq[1::7])]  # repeated texture: equal descriptors, equal distances
    src = rng.integers(0, 1500, 900)
    uv_p = uv_q[src] + rng.normal(0, 2.0, (900, 2))
    dp = dq[src].copy()
    dp[rng.random(dp.shape) < 0.1] ^= 0x0F
    uv_p = np.concatenate([uv_p, rng.uniform(-50, 700, (100, 2))])
    dp = np.concatenate([dp, rng.integers(0, 256, (100, 32), dtype=np.uint8)])
    got = features.projection_matches(uv_q, dq, uv_p, dp, radius, max_hamming)
    assert got.shape[1] == 2 and len(got) > 100
    assert len(set(got[:, 0])) == len(got) == len(set(got[:, 1]))  # one to one
    assert set(map(tuple, got.tolist())) == reference_projection_matches(uv_q, dq, uv_p, dp, radius, max_hamming)


def test_projection_matches_of_nothing_and_a_bad_radius():
    uv, d = np.zeros((3, 2)), np.zeros((3, 32), np.uint8)
    assert features.projection_matches(uv, None, uv, d, 5.0, 64).shape == (0, 2)
    assert features.projection_matches(uv, d, np.zeros((0, 2)), d[:0], 5.0, 64).shape == (0, 2)
    assert features.projection_matches(uv, d, uv + 100.0, d, 5.0, 64).shape == (0, 2)  # none within the radius
    with pytest.raises(ValueError, match="projection_matches: radius must be > 0, got 0.0"):
        features.projection_matches(uv, d, uv, d, 0.0, 64)
    with pytest.raises(ValueError, match=r"projection_matches: 3 point descriptors must be \(3, 32\) uint8, got int64 \(3, 32\)"):
        features.projection_matches(uv, d, uv, d.astype(np.int64), 5.0, 64)
    far = np.array([[1e9, 1e9], [0.5, 0.0]])  # a point far outside: no grid of its extent, the near one matched
    np.testing.assert_array_equal(features.projection_matches(uv, d, far, d[:2], 1.0, 64), [[0, 1]])


def test_an_image_smaller_than_orbs_patch_has_no_keypoints():
    uv, desc = features.keypoints(np.zeros((1, 1, 3), np.uint8))
    assert uv.shape == (0, 2) and desc is None
    assert features.ratio_matches(None, np.zeros((5, 32), np.uint8)).shape == (0, 2)


def test_a_narrow_image_is_detected_upsampled_to_min_width(sample_root):
    """A 160x120 copy of a real frame: detected at 640 wide, its keypoints in its own pixels (the 640x480 frame's
    keypoints of the same ORB call, scaled by 1/4 with pixel centres kept), many more than ORB finds at 160x120."""
    import cv2

    from distillpose_jax.data import load_color, load_scene

    full = load_color(load_scene(sample_root, "redkitchen").train[0].color_path)
    small = cv2.resize(full, (160, 120), interpolation=cv2.INTER_AREA)
    uv, desc = features.keypoints(small)
    big = cv2.resize(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), (640, 480), interpolation=cv2.INTER_CUBIC)
    kps, ref_desc = cv2.ORB_create(features.N_FEATURES).detectAndCompute(big, None)
    ref = (np.array([k.pt for k in kps], np.float32) + 0.5) / 4 - 0.5
    np.testing.assert_allclose(uv, ref, atol=1e-5)
    np.testing.assert_array_equal(desc, ref_desc)
    assert uv.min() >= -0.5 and uv[:, 0].max() < 160 and uv[:, 1].max() < 120
    raw = cv2.ORB_create(features.N_FEATURES).detect(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), None)
    assert len(uv) > 5 * max(len(raw), 1)
    wide_uv, _ = features.keypoints(full)  # 640 wide: not resampled
    assert len(wide_uv) == len(cv2.ORB_create(features.N_FEATURES).detect(cv2.cvtColor(full, cv2.COLOR_RGB2GRAY), None))
