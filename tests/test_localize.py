import itertools
import json
import subprocess
import sys
from pathlib import Path

import chex
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from distillpose_jax import Database, build_database, load_model, localize, localize_batch
from distillpose_jax import geometry as G
from distillpose_jax.data import load_color
from distillpose_jax.localization import LocalizeError, preprocess
from distillpose_jax.nnnet import filter_poses, filter_poses_batch, filter_rotation, filter_translation

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tiny_cfg, finetuned):
    from distillpose_jax.data.resolve import load_scenes

    _, scenes = load_scenes(tiny_cfg.data)
    return scenes["synth00"]


@pytest.fixture(scope="module")
def model(finetuned):
    return load_model(finetuned)


@pytest.fixture(scope="module")
def db(model, scene):
    return build_database(model, scene.train, progress=False, batch_size=8)


def slow_localize(model, db, image):
    """Explicit loop: encode, scan every database entry, P1, compose."""
    f_q = np.asarray(model.embed(preprocess(image, model.image_size)))[0]
    best, best_d = -1, np.inf
    for i, d in enumerate(db.descriptors):
        dist = np.sqrt(np.sum((d - f_q) ** 2))
        if dist < best_d:
            best, best_d = i, dist
    t_rel, q_rel = model.relative(jnp.asarray(db.descriptors[best : best + 1]), jnp.asarray(f_q[None]))
    t = db.t[best] + np.asarray(t_rel)[0]
    q = np.asarray(G.quat_mul(db.q[best], G.quat_normalize(np.asarray(q_rel)[0])))
    return t, q, best, best_d


def test_localize_matches_the_slow_reference(model, db, scene):
    assert db.descriptors.shape == (len(scene.train), 64)
    imgs = [load_color(f.color_path) for f in scene.test[:5]]
    batched = localize_batch(np.stack(imgs), db)
    for i, img in enumerate(imgs):
        t, q, idx, dist = slow_localize(model, db, img)
        single = localize(img, db)
        for p, j in ((single, None), (batched, i)):
            pick = (lambda a: a) if j is None else (lambda a, j=j: a[j])
            assert int(pick(p.index)) == idx and pick(p.name) == db.names[idx]
            np.testing.assert_allclose(pick(p.distance), dist, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(pick(p.t), t, atol=1e-4)
            assert float(G.rotation_error_deg(pick(p.q), q)) < 0.05
    assert single.t.shape == (3,) and batched.t.shape == (5, 3)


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


def test_database_round_trip_and_mismatches(model, db, tmp_path, pretrained):
    path = db.save(tmp_path / "db.npz")
    back = Database.load(path, model)
    np.testing.assert_array_equal(back.descriptors, db.descriptors)
    assert back.names == db.names and back.fingerprint == model.fingerprint
    other = load_model(pretrained, layer=2)
    with pytest.raises(LocalizeError, match="descriptors are 64-d, the model's layer 2 gives 128-d"):
        Database.load(path, other)
    with pytest.raises(LocalizeError, match="built by model .* rebuild it"):
        Database.load(path, load_model(pretrained, layer=1))
    bad = Database(db.descriptors.copy(), db.t, db.q, db.names, db.scene, db.fingerprint)
    bad.descriptors[0, 0] = np.nan
    bad.save(tmp_path / "nan.npz")
    with pytest.raises(LocalizeError, match="non-finite"):
        Database.load(tmp_path / "nan.npz")
    with pytest.raises(LocalizeError, match="not found"):
        Database.load(tmp_path / "missing.npz")


# ------------------------------------------------------------------ NN-Net filtering

def _neighbours(seed=0, k=5):
    rng = np.random.default_rng(seed)
    t_q = np.array([1.0, 2.0, 0.5])
    q_q = Rotation.random(random_state=seed).as_quat()[[3, 0, 1, 2]]
    centres = t_q + rng.normal(size=(k, 3))
    q_db = Rotation.random(k, random_state=seed + 1).as_quat()[:, [3, 0, 1, 2]]
    t_rel, q_rel = (np.asarray(a) for a in G.relative_pose(centres, q_db, t_q, q_q))
    return t_q, q_q, centres, q_db, t_rel, q_rel


def test_nnnet_exact_neighbours_give_the_exact_pose():
    t_q, q_q, centres, q_db, t_rel, q_rel = _neighbours()
    t_rel_scaled = t_rel * np.array([0.3, 2.0, 1.0, 0.7, 1.5])[:, None]  # only directions matter
    t, q = filter_poses(centres, q_db, t_rel_scaled, q_rel)
    np.testing.assert_allclose(t, t_q, atol=1e-5)
    assert float(G.rotation_error_deg(q, q_q)) < 1e-3


def test_nnnet_rejects_one_outlier_among_five():
    t_q, q_q, centres, q_db, t_rel, q_rel = _neighbours(seed=3)
    t_rel = t_rel.copy()
    q_rel = q_rel.copy()
    t_rel[2] = np.array([0.0, 0.0, 1.0]) * np.linalg.norm(t_rel[2]) if abs(t_rel[2][2]) < 0.5 else np.array([1.0, 0, 0])
    q_rel[2] = np.asarray(G.quat_mul(q_rel[2], Rotation.from_euler("x", 70, degrees=True).as_quat()[[3, 0, 1, 2]]))
    t, n_t = filter_translation(centres, t_rel)
    assert n_t == 4
    np.testing.assert_allclose(t, t_q, atol=1e-5)
    q_hyp = np.asarray(G.compose_pose(centres, q_db, t_rel, q_rel)[1])
    q, n_q = filter_rotation(q_hyp)
    assert n_q == 4 and float(G.rotation_error_deg(q, q_q)) < 1e-3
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
    t_hyp, q_hyp = (np.asarray(a, np.float64) for a in G.compose_pose(db_t, db_q, t_rel, q_rel))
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
    counts = [sum(float(G.rotation_error_deg(qa, qb)) < thr_r for qb in q_hyp) for qa in q_hyp]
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
        cases.append((centres, q_db, t_rel + noise, np.asarray(G.quat_mul(q_rel, q_noise))))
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


def test_nnnet_method_runs_through_localize(pretrained, scene):
    m4 = load_model(pretrained, layer=4)
    db4 = build_database(m4, scene.train, progress=False, batch_size=8)
    p = localize(load_color(scene.test[0].color_path), db4, method="nnnet")
    assert p.t.shape == (3,) and np.all(np.isfinite(p.t)) and abs(np.linalg.norm(p.q) - 1) < 1e-5


def test_evaluate_json_schema(pretrained, finetuned, tmp_path):
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate"), "--pretrain", str(pretrained), "--layer", "1,4",
                        "--finetune", str(finetuned), "--json", str(out), "--plots", str(tmp_path / "plots")],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Information Retrieval Median Localization Error" in r.stdout and "| L1 (PL+PA+H) |" in r.stdout
    doc = json.loads(out.read_text())
    names = [row["name"] for row in doc["rows"]]
    assert names == ["NN-Net (ours)", "L1 (PL)", "L4 (PL)", "L1 (PL+PA+H)", "Thumbnail (floor)"]
    for row in doc["rows"]:
        assert set(row["scenes"]) == set(doc["scenes"]) == {"synth00", "synth01"}
        for s in row["scenes"].values():
            for part in ("retrieval", "regression"):
                assert set(s[part]) == {"t_median_m", "r_median_deg"} and all(np.isfinite(list(s[part].values())))
            assert set(s["thresholds"]) == {"5cm_5deg", "10cm_10deg", "25cm_10deg"}
        np.testing.assert_allclose(row["average"]["regression"]["t_median_m"],
                                   np.mean([s["regression"]["t_median_m"] for s in row["scenes"].values()]))
    assert (tmp_path / "plots" / "error_cdf.png").is_file() and (tmp_path / "plots" / "trajectory_synth00.png").is_file()


def test_chunked_search_equals_the_plain_one():
    from distillpose_jax.localization import nearest_neighbours, nearest_neighbours_chunked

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
    from distillpose_jax.benchmark import _random_model

    big, small, deep = _random_model("distilled", 128), _random_model("distilled", 32), _random_model("layerwise", 32)
    assert big.maps_single_images and not small.maps_single_images and not deep.maps_single_images
    x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 128, 128, 3)), jnp.uint8)
    np.testing.assert_allclose(np.asarray(big.embed_many(x)), np.asarray(big.embed(x)), rtol=1e-5, atol=1e-6)
