"""ORB keypoints and matching (``inference.features``): node-restricted matching against a slow reference, and
images too small for ORB's patch."""

import numpy as np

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


def test_node_matches_equal_a_slow_reference():
    rng = np.random.default_rng(0)
    dd = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    dq = dd[rng.permutation(400)[:250]].copy()
    dq[rng.random(dq.shape) < 0.05] ^= 0xFF  # noisy copies of some database descriptors
    dq = np.concatenate([dq, rng.integers(0, 256, (50, 32), dtype=np.uint8)])
    nd, nq = rng.integers(0, 6, 400), rng.integers(0, 6, 300)
    got = features.node_matches(dq, nq, dd, nd, 0.8)
    want = reference_node_matches(dq, nq, dd, nd, 0.8)
    assert len(want) > 20
    np.testing.assert_array_equal(got[np.lexsort(got.T[::-1])], want[np.lexsort(want.T[::-1])])
    # one node for all: the same as brute-force ratio matching
    one = features.node_matches(dq, np.zeros(300, int), dd, np.zeros(400, int), 0.8)
    brute = features.ratio_matches(dq, dd, 0.8)
    assert set(map(tuple, one)) == set(map(tuple, brute))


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
