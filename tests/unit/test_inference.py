"""Inference without training: random-weight models against slow references (seconds, no fixture runs)."""

import dataclasses
import itertools

import chex
import jax.numpy as jnp
import numpy as np
import pytest
from reference import assert_localize_matches_reference
from scipy.spatial.transform import Rotation

from distillpose_jax import Database, build_database, localize
from distillpose_jax import geometry
from distillpose_jax.config import load_config
from distillpose_jax.inference import LocalizeError, Localizer
from distillpose_jax.inference.model import random_model
from distillpose_jax.inference.nnnet import filter_poses, filter_poses_batch, filter_rotation, filter_translation
from distillpose_jax.inference.search import nearest_neighbours, nearest_neighbours_chunked
from distillpose_jax.localize_options import LocalizeOptions

TINY_BLOCKS = load_config("tiny").model.stage_blocks  # a layerwise model's shapes and refusals, not ResNet34's compile


@pytest.fixture(scope="module")
def model():
    return random_model("distilled", 32)


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).integers(0, 256, (40, 48, 64, 3)).astype(np.uint8)


@pytest.fixture(scope="module")
def db(model, images):
    rng = np.random.default_rng(1)
    q = rng.normal(size=(32, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return build_database(model, images[:32], poses=(rng.normal(size=(32, 3)), q), progress=False, batch_size=8)


def test_localize_matches_the_slow_reference(model, db, images):
    single, batched = assert_localize_matches_reference(model, db, list(images[32:37]))
    chex.assert_shape([single.t, batched.t, batched.q], [(3,), (5, 3), (5, 4)])


def test_bad_queries_and_databases(model, db, tmp_path):
    with pytest.raises(LocalizeError, match="must be an RGB image"):
        localize(np.zeros((8, 8), np.uint8), db)
    with pytest.raises(LocalizeError, match="3 \\(RGB\\) channels"):
        localize(np.zeros((8, 8, 4), np.uint8), db)
    with pytest.raises(LocalizeError, match="dtype int32"):
        localize(np.zeros((8, 8, 3), np.int32), db)
    with pytest.raises(LocalizeError, match="must be 32x32"):
        localize(np.zeros((8, 8, 3), np.float32), db)
    empty = Database(np.zeros((0, 64), np.float32), np.zeros((0, 3)), np.zeros((0, 4)), [], "x", model.fingerprint, 1, model)
    with pytest.raises(LocalizeError, match="empty"):
        localize(np.zeros((8, 8, 3), np.uint8), empty)


def test_database_round_trip_and_mismatches(model, db, tmp_path):
    path = db.save(tmp_path / "db.npz")
    back = Database.load(path, model)
    np.testing.assert_array_equal(back.descriptors, db.descriptors)
    assert back.names == db.names and back.fingerprint == model.fingerprint
    with pytest.raises(LocalizeError, match="descriptors are 64-d, the model's layer 4 gives 512-d"):
        Database.load(path, random_model("layerwise", 32, blocks=TINY_BLOCKS))
    with pytest.raises(LocalizeError, match="built by model .* rebuild it"):
        Database.load(path, random_model("distilled", 32, seed=1))
    bad = Database(db.descriptors.copy(), db.t, db.q, db.names, db.scene, db.fingerprint)
    bad.descriptors[0, 0] = np.nan
    bad.save(tmp_path / "nan.npz")
    with pytest.raises(LocalizeError, match="non-finite"):
        Database.load(tmp_path / "nan.npz")
    with pytest.raises(LocalizeError, match="not found"):
        Database.load(tmp_path / "missing.npz")


def test_localizer_equals_localize_and_leaves_the_database_as_it_was(model, db, images):
    loc = Localizer(model, db)
    queries = images[32:37]
    a, b = loc(queries, LocalizeOptions(top_k=3)), localize(queries, db, top_k=3)
    for field in ("t", "q", "index", "distance", "confidence"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    other = random_model("distilled", 32, seed=1)
    other_db = build_database(other, images[:32], poses=(db.t, db.q), progress=False, batch_size=8)
    p = localize(queries[0], other_db)
    assert other_db.model is other and db.model is model  # no model is attached behind the caller's back
    assert np.asarray(p.t).shape == (3,)
    with pytest.raises(LocalizeError, match="built by model .* but the model in use is .* rebuild it with bin/build-db"):
        Localizer(other, db)
    with pytest.raises(LocalizeError, match="built by model"):
        localize(queries[0], db, model=other)
    with pytest.raises(LocalizeError, match="backend must be 'jax', 'onnx' or the path of an exported encoder"):
        loc(queries[0], backend="tpu")
    with pytest.raises(LocalizeError, match="encoder file not found"):
        loc(queries[0], backend="missing/encoder.int8.onnx")
    with pytest.raises(LocalizeError, match="the database has no model"):
        localize(queries[0], dataclasses.replace(db, model=None))


# ------------------------------------------------------------------ NN-Net filtering

def _neighbours(seed=0, k=5):
    rng = np.random.default_rng(seed)
    t_q = np.array([1.0, 2.0, 0.5])
    q_q = Rotation.random(random_state=seed).as_quat()[[3, 0, 1, 2]]
    centres = t_q + rng.normal(size=(k, 3))
    q_db = Rotation.random(k, random_state=seed + 1).as_quat()[:, [3, 0, 1, 2]]
    t_rel, q_rel = (np.asarray(a) for a in geometry.relative_pose(centres, q_db, t_q, q_q))
    return t_q, q_q, centres, q_db, t_rel, q_rel


def test_nnnet_exact_neighbours_give_the_exact_pose():
    t_q, q_q, centres, q_db, t_rel, q_rel = _neighbours()
    t_rel_scaled = t_rel * np.array([0.3, 2.0, 1.0, 0.7, 1.5])[:, None]  # only directions matter
    t, q = filter_poses(centres, q_db, t_rel_scaled, q_rel)
    np.testing.assert_allclose(t, t_q, atol=1e-5)
    assert float(geometry.rotation_error_deg(q, q_q)) < 1e-3


def test_nnnet_rejects_one_outlier_among_five():
    t_q, q_q, centres, q_db, t_rel, q_rel = _neighbours(seed=3)
    t_rel = t_rel.copy()
    q_rel = q_rel.copy()
    t_rel[2] = np.array([0.0, 0.0, 1.0]) * np.linalg.norm(t_rel[2]) if abs(t_rel[2][2]) < 0.5 else np.array([1.0, 0, 0])
    q_rel[2] = np.asarray(geometry.quat_mul(q_rel[2], Rotation.from_euler("x", 70, degrees=True).as_quat()[[3, 0, 1, 2]]))
    t, n_t = filter_translation(centres, t_rel)
    assert n_t == 4
    np.testing.assert_allclose(t, t_q, atol=1e-5)
    q_hyp = np.asarray(geometry.compose_pose(centres, q_db, t_rel, q_rel)[1])
    q, n_q = filter_rotation(q_hyp)
    assert n_q == 4 and float(geometry.rotation_error_deg(q, q_q)) < 1e-3
    # Single-neighbour DistillPose would have been off by the outlier if it were the nearest one.
    t_single = centres[2] + t_rel[2]
    assert np.linalg.norm(t_single - t_q) > 0.1


def test_nnnet_parallel_rays_fall_back_to_the_nearest_neighbour():
    centres = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    t_rel = np.tile([[1.0, 0.0, 0.0]], (5, 1))  # all rays along one line: no triangulation
    q = np.tile([[1.0, 0, 0, 0]], (5, 1))
    t, _ = filter_translation(centres, t_rel)
    assert t is None
    t, q_out = filter_poses(centres, q, t_rel, q)
    np.testing.assert_allclose(t, centres[0] + t_rel[0])


def _reference_filter_poses(db_t, db_q, t_rel, q_rel, thr_t=10.0, thr_r=20.0):
    """NN-Net's filtering written plainly, one query, loops over ray pairs and neighbours."""
    t_hyp, q_hyp = (np.asarray(a, np.float64) for a in geometry.compose_pose(db_t, db_q, t_rel, q_rel))
    dirs = [d / max(np.linalg.norm(d), 1e-12) for d in np.asarray(t_rel, np.float64)]
    hyps = []
    for i, j in itertools.combinations(range(len(db_t)), 2):
        c1, d1, c2, d2 = db_t[i], dirs[i], db_t[j], dirs[j]
        w = c1 - c2
        a, b, c, d, e = d1 @ d1, d1 @ d2, d2 @ d2, d1 @ w, d2 @ w
        den = a * c - b * b
        if den < 1e-6:
            continue
        h = 0.5 * ((c1 + (b * e - c * d) / den * d1) + (c2 + (a * e - b * d) / den * d2))
        n = 0
        for m in range(len(db_t)):
            v = h - db_t[m]
            cos = abs(dirs[m] @ v) / max(np.linalg.norm(dirs[m]) * np.linalg.norm(v), 1e-12)
            n += np.degrees(np.arccos(min(cos, 1.0))) < thr_t
        hyps.append((h, n))
    best = max([n for _, n in hyps], default=0)
    t = np.mean([h for h, n in hyps if n == best], 0) if best >= 2 else t_hyp[0]
    counts = [sum(float(geometry.rotation_error_deg(qa, qb)) < thr_r for qb in q_hyp) for qa in q_hyp]
    if max(counts) >= 2:
        members = [q for q, n in zip(q_hyp, counts) if n == max(counts)]
        sel = np.stack([qq if qq @ members[0] >= 0 else -qq for qq in members]).sum(0)
        q = sel / np.linalg.norm(sel)
        q = q if q[0] >= 0 else -q
    else:
        q = q_hyp[0]
    return t, q


def test_nnnet_vectorised_filter_equals_the_plain_loops():
    rng = np.random.default_rng(11)
    cases = []
    for seed in range(40):
        t_q, q_q, centres, q_db, t_rel, q_rel = _neighbours(seed=seed)
        noise = rng.normal(size=t_rel.shape) * rng.choice([0.0, 0.05, 0.5])  # exact, noisy, mostly outliers
        q_noise = Rotation.from_rotvec(rng.normal(size=(5, 3)) * rng.choice([0.0, 0.1, 0.6])).as_quat()[:, [3, 0, 1, 2]]
        cases.append((centres, q_db, t_rel + noise, np.asarray(geometry.quat_mul(q_rel, q_noise))))
    centres = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]])
    cases.append((centres, np.tile([[1.0, 0, 0, 0]], (5, 1)), np.tile([[1.0, 0, 0]], (5, 1)),
                  Rotation.random(5, random_state=1).as_quat()[:, [3, 0, 1, 2]]))  # parallel rays, no consensus
    db_t, db_q, t_rel, q_rel = (np.stack(x) for x in zip(*cases))
    t_b, q_b = filter_poses_batch(db_t, db_q, t_rel, q_rel)
    chex.assert_shape([t_b, q_b], [(len(cases), 3), (len(cases), 4)])
    for i, case in enumerate(cases):
        t_ref, q_ref = _reference_filter_poses(*case)
        np.testing.assert_allclose(t_b[i], t_ref, atol=1e-6, err_msg=f"case {i}")
        np.testing.assert_allclose(q_b[i], q_ref, atol=1e-6, err_msg=f"case {i}")  # both canonical (w >= 0)
        np.testing.assert_allclose(filter_poses(*case)[0], t_ref, atol=1e-6)


def test_chunked_search_equals_the_plain_one():
    rng = np.random.default_rng(0)
    desc = jnp.asarray(rng.normal(size=(1000, 64)), jnp.float32)
    sq = jnp.sum(desc * desc, -1)
    q = jnp.asarray(rng.normal(size=(7, 64)), jnp.float32)
    i_ref, d_ref = nearest_neighbours(q, desc, sq, 1)
    for chunk in (96, 100, 4096, None):  # 10 blocks + a remainder, 10 whole blocks, one block, the default
        i, d = nearest_neighbours_chunked(q, desc, sq, chunk=chunk)
        np.testing.assert_array_equal(np.asarray(i), np.asarray(i_ref)[:, 0])
        np.testing.assert_allclose(np.asarray(d), np.asarray(d_ref)[:, 0], rtol=1e-4)
    tied = jnp.concatenate([desc, desc])  # every entry twice: the first copy must win, as with argmin
    i, _ = nearest_neighbours_chunked(q, tied, jnp.concatenate([sq, sq]), chunk=96)
    np.testing.assert_array_equal(np.asarray(i), np.asarray(i_ref)[:, 0])
    brute = np.argmin(((np.asarray(q)[:, None] - np.asarray(desc)[None]) ** 2).sum(-1), 1)
    np.testing.assert_array_equal(np.asarray(i), brute)


def test_embed_many_maps_only_the_stage1_encoder_on_large_inputs_with_equal_results():
    big, small, deep = random_model("distilled", 128), random_model("distilled", 32), random_model("layerwise", 32, blocks=TINY_BLOCKS)
    assert big.maps_single_images and not small.maps_single_images and not deep.maps_single_images
    x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 128, 128, 3)), jnp.uint8)
    np.testing.assert_allclose(np.asarray(big.embed_many(x)), np.asarray(big.embed(x)), rtol=1e-5, atol=1e-6)
