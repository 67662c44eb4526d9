"""ORB keypoints and matching (``inference.features``): node-restricted matching against a slow reference, and
images too small for ORB's patch."""

import numpy as np
import pytest

from distillpose_jax.inference import features


def reference_node_matches(dq, nq, dd, nd, ratio):
    out = []
    for i in range(len(dq)):
        cand = np.flatnonzero(nd == nq[i])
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


def test_node_matches_refuses_nodes_outside_the_table():
    dd = np.zeros((4, 32), np.uint8)
    table = features.NodeTable.build(dd, np.zeros(4, int), [0, 4], 2)
    with pytest.raises(ValueError, match=r"node_matches: 3 query descriptors need as many nodes in \[0, 2\)"):
        features.node_matches(np.zeros((3, 32), np.uint8), np.array([0, 1, 2]), table, [0])
    assert [len(m) for m in features.node_matches(None, np.zeros(0, int), table, [0, 0])] == [0, 0]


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
