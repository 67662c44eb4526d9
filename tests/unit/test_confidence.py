"""Per-query confidence, the half-step, gated and top-k fusion variants of localize, and how evaluation ranks by confidence."""

import chex
import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from distillpose_jax import Database, build_database, localize
from distillpose_jax import geometry
from distillpose_jax.eval.evaluate import variant_name
from distillpose_jax.eval.metrics import confidence_ranking, rejection_curve
from distillpose_jax.inference import LocalizeError, localize_ensemble
from distillpose_jax.inference.confidence import (
    calibration_distances,
    confidence,
    sequence_groups,
)
from distillpose_jax.inference.model import preprocess as localize_preprocess
from distillpose_jax.inference.model import random_model


def slow_calibration(desc, groups, window):
    """Reference: for every entry, the nearest entry outside its own temporal window, by a double loop."""
    pos = {}
    positions = []
    for g in groups:
        positions.append(pos.get(g, 0))
        pos[g] = positions[-1] + 1
    out = []
    for i in range(len(desc)):
        best = np.inf
        for j in range(len(desc)):
            if groups[i] == groups[j] and abs(positions[i] - positions[j]) <= window:
                continue
            best = min(best, float(np.linalg.norm(desc[i] - desc[j])))
        if np.isfinite(best):
            out.append(best)
    return np.sort(out)


@pytest.mark.parametrize("window,chunk", [(0, 1000), (3, 7), (40, 5)])
def test_calibration_equals_the_slow_reference(window, chunk):
    rng = np.random.default_rng(window)
    desc = rng.normal(size=(45, 6))
    names = [f"/seq-0{1 + i % 2}/frame-{i:06d}.color.png" for i in range(45)]  # interleaved sequences
    groups = sequence_groups(names)
    np.testing.assert_allclose(calibration_distances(desc, groups, window, chunk), slow_calibration(desc, groups, window),
                               rtol=1e-9)


def test_sequence_groups_from_names():
    g = sequence_groups(["/seq-01/a.png", "/seq-02/b.png", "/seq-01/c.png", "plain.png"])
    assert g[0] == g[2] and len(set(g.tolist())) == 3


def test_confidence_is_the_fraction_of_calibration_distances_at_or_above():
    cal = np.array([1.0, 2.0, 2.0, 3.0])
    d = np.array([0.5, 1.0, 2.0, 2.5, 3.0, 9.0])
    want = np.array([np.mean(cal >= x) for x in d])
    np.testing.assert_allclose(confidence(d, cal), want, atol=1e-7)
    np.testing.assert_allclose(jax.jit(confidence)(d, cal), want, atol=1e-7)  # jit = no jit
    assert np.all(np.asarray(confidence(d, np.zeros(0))) == 0)


def test_quat_power_is_slerp_from_the_identity():
    rng = np.random.default_rng(3)
    for q in Rotation.random(20, random_state=4):
        ref = Slerp([0, 1], Rotation.concatenate([Rotation.identity(), q]))
        for s in (0.0, 0.25, 0.5, 1.0):
            got = np.asarray(geometry.quat_power(q.as_quat()[[3, 0, 1, 2]], s))
            want = ref(s).as_quat()[[3, 0, 1, 2]]
            assert abs(abs(got @ want) - 1) < 1e-6
    np.testing.assert_allclose(geometry.quat_power(np.array([1.0, 0, 0, 0]), 0.5), [1, 0, 0, 0])
    q = rng.normal(size=4)
    np.testing.assert_allclose(geometry.quat_power(q, 0.5), geometry.quat_power(-q, 0.5), atol=1e-7)  # q and -q: one rotation
    chex.assert_shape(geometry.quat_power(rng.normal(size=(2, 5, 4)), 0.3), (2, 5, 4))


def test_half_step_lands_halfway_between_neighbour_and_head():
    rng = np.random.default_rng(5)
    t_db, t_rel = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    q_db = geometry.quat_normalize(rng.normal(size=(6, 4)))
    q_rel = geometry.quat_canonical(geometry.quat_normalize(rng.normal(size=(6, 4))))
    for frame in ("world", "camera"):
        t_full, q_full = geometry.compose_pose(t_db, q_db, t_rel, q_rel, frame)
        t_half, q_half = geometry.compose_pose(t_db, q_db, *geometry.partial_relative_pose(t_rel, q_rel, 0.5), frame)
        np.testing.assert_allclose(t_half, (np.asarray(t_full) + t_db) / 2, atol=1e-6)
        # half the rotation angle from the neighbour, on the geodesic to the head's estimate
        np.testing.assert_allclose(geometry.rotation_error_deg(q_half, q_db), geometry.rotation_error_deg(q_full, q_db) / 2, atol=1e-3)
        np.testing.assert_allclose(geometry.rotation_error_deg(q_half, q_full), geometry.rotation_error_deg(q_full, q_db) / 2, atol=1e-3)


@pytest.fixture(scope="module")
def model():
    return random_model("distilled", 32)


@pytest.fixture(scope="module")
def db(model):
    rng = np.random.default_rng(1)
    imgs = rng.integers(0, 256, (24, 32, 32, 3)).astype(np.uint8)
    q = geometry.quat_canonical(geometry.quat_normalize(rng.normal(size=(24, 4))))
    names = [f"/seq-0{1 + i // 12}/frame-{i % 12:06d}.color.png" for i in range(24)]
    return build_database(model, imgs, poses=(rng.normal(size=(24, 3)), np.asarray(q)), names=names, progress=False,
                          batch_size=8)


@pytest.fixture(scope="module")
def queries():
    return np.random.default_rng(2).integers(0, 256, (6, 32, 32, 3)).astype(np.uint8)


def test_localize_carries_the_confidence_of_its_neighbour_distance(model, db, queries):
    p = localize(queries, db)
    want = [np.mean(db.confidence_calibration() >= d) for d in p.distance]
    np.testing.assert_allclose(p.confidence, want, atol=1e-6)
    chex.assert_shape(p.confidence, (6,))
    assert 0.0 <= float(localize(queries[0], db).confidence) <= 1.0
    ens = localize_ensemble(queries, [db, db])  # members' mean
    np.testing.assert_allclose(ens.confidence, p.confidence, atol=1e-7)


def test_head_step_and_gate_variants(model, db, queries):
    full = localize(queries, db)
    np.testing.assert_allclose(localize(queries, db, head_step=1.0).t, full.t)
    none = localize(queries, db, head_step=0.0)
    np.testing.assert_allclose(none.t, full.neighbour_t, atol=1e-6)
    assert np.all(np.asarray(geometry.rotation_error_deg(none.q, full.neighbour_q)) < 0.05)
    half = localize(queries, db, head_step=0.5)
    np.testing.assert_allclose(half.t, (full.t + full.neighbour_t) / 2, atol=1e-5)
    np.testing.assert_array_equal(half.index, full.index)
    # the gate keeps the neighbour's pose exactly where the confidence is below it
    gate = float(np.median(full.confidence))
    gated = localize(queries, db, gate=gate)
    low = full.confidence < gate
    assert low.any() and (~low).any()
    np.testing.assert_allclose(gated.t[low], full.neighbour_t[low], atol=1e-6)
    np.testing.assert_allclose(gated.t[~low], full.t[~low], atol=1e-6)
    np.testing.assert_allclose(localize(queries, db, gate=0.0).t, full.t)


def slow_top_k(model, db, queries, k):
    """Reference for top-k fusion: per query, a loop over its k nearest entries, one head call each."""
    variables, layer = model.variables, model.layer
    f_q = np.asarray(model.model.apply(variables, localize_preprocess(queries, model.image_size), layer,
                                       method=type(model.model).embed_at))
    t_out, q_out = [], []
    for f in f_q:
        order = np.argsort(((db.descriptors - f) ** 2).sum(-1), kind="stable")[:k]
        ts, qs = [], []
        for i in order:
            t_rel, q_rel = model.model.apply(variables, db.descriptors[i][None], f[None], layer, method=type(model.model).pose_at)
            t, q = geometry.compose_pose(db.t[i][None], db.q[i][None], t_rel, q_rel, frame=model.frame)
            ts.append(np.asarray(t)[0])
            qs.append(np.asarray(q)[0])
        t, q = geometry.mean_pose(np.stack(ts), np.stack(qs))
        t_out.append(np.asarray(t))
        q_out.append(np.asarray(q))
    return np.stack(t_out), np.stack(q_out)


def test_top_k_fusion_equals_the_slow_reference(model, db, queries):
    full = localize(queries, db)
    one = localize(queries, db, top_k=1)
    np.testing.assert_array_equal(one.t, full.t)
    fused = localize(queries, db, top_k=3)
    t_ref, q_ref = slow_top_k(model, db, queries, 3)
    np.testing.assert_allclose(fused.t, t_ref, atol=1e-5)
    assert np.all(np.asarray(geometry.rotation_error_deg(fused.q, q_ref)) < 0.01)
    # the nearest entry, its pose and the confidence are unchanged; the pose is not the 1-NN one
    np.testing.assert_array_equal(fused.index, full.index)
    np.testing.assert_allclose(fused.confidence, full.confidence)
    assert not np.allclose(fused.t, full.t)
    # more neighbours than entries: all of them
    np.testing.assert_allclose(localize(queries, db, top_k=10 * len(db)).t, localize(queries, db, top_k=len(db)).t)
    chex.assert_shape(localize(queries[0], db, top_k=3).t, (3,))


def test_bad_variant_arguments(db, queries):
    for bad in (0, -2, 2.5, True):
        with pytest.raises(LocalizeError, match=r"top_k must be an integer >= 1, got " + repr(bad).replace(".", r"\.")):
            localize(queries, db, top_k=bad)
    with pytest.raises(LocalizeError, match="variants of method 'distillpose'"):
        localize(queries, db, method="nnnet", top_k=5)
    with pytest.raises(LocalizeError, match=r"head_step must be in \[0, 1\], got 1.5"):
        localize(queries, db, head_step=1.5)
    with pytest.raises(LocalizeError, match=r"gate must be in \[0, 1\] \(a confidence\), got -0.1"):
        localize(queries, db, gate=-0.1)
    with pytest.raises(LocalizeError, match="variants of method 'distillpose'"):
        localize(queries, db, method="nnnet", head_step=0.5)


def test_calibration_round_trips_and_is_checked(model, db, tmp_path):
    path = db.save(tmp_path / "db.npz")
    back = Database.load(path, model)
    np.testing.assert_array_equal(back.calibration, db.confidence_calibration())
    assert back.calibration_window == db.calibration_window
    # a database file without calibration (an older file): computed from its descriptors and names
    with np.load(path) as z:
        members = {k: z[k] for k in z.files if k != "calibration"}
    np.savez(tmp_path / "old.npz", **members)
    np.testing.assert_allclose(Database.load(tmp_path / "old.npz", model).confidence_calibration(), back.calibration)
    for bad in (np.array([2.0, 1.0]), np.array([np.nan]), np.array([-1.0, 0.5]), np.ones((2, 2)), np.zeros(0),
                np.array([0.5, 1e30])):  # emptied or 1e30: every confidence pinned at 0 or 1
        np.savez(tmp_path / "bad.npz", **{**members, "calibration": bad})
        with pytest.raises(LocalizeError, match=r"calibration must be \d+ sorted, finite, non-negative distances \(one "
                                                r"per entry with a neighbour outside its window\) no longer than two "
                                                "descriptors can be apart"):
            Database.load(tmp_path / "bad.npz", model)


@pytest.mark.parametrize("change, message", [
    (lambda m: m | {"names": m["names"][:-1] + m["names"][:1]}, "frame name '.*' appears more than once"),
    (lambda m: m | {"layer": "abc"}, "layer must be an integer 1..4, got 'abc'"),
    (lambda m: m | {"scene": 7}, "scene and fingerprint must be strings, got 7, "),
])
def test_database_meta_is_checked(model, db, tmp_path, change, message):
    import json

    path = db.save(tmp_path / "db.npz")
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    meta = change(json.loads(members["meta"].tobytes().decode()))
    members["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "bad.npz", **members)
    with pytest.raises(LocalizeError, match=f"bad.npz: {message}"):
        Database.load(tmp_path / "bad.npz", model)


def test_confidence_ranking_and_rejection_curve():
    e_t = np.array([0.5, 0.1, 0.2, 0.9, 0.05])
    e_r = np.array([5.0, 1.0, 2.0, 9.0, 0.5])
    conf = np.array([0.2, 0.9, 0.7, 0.1, 0.8])  # ranks the errors perfectly
    r = confidence_ranking(e_t, e_r, conf, keep=0.6)  # the 3 most confident: 0.1, 0.2, 0.05
    assert r["t_median_m"] == pytest.approx(0.1) and r["r_median_deg"] == pytest.approx(1.0)
    assert r["t_median_all_m"] == pytest.approx(0.2) and r["kept_fraction"] == pytest.approx(0.6)
    curve = rejection_curve(e_t, e_r, conf, fractions=[0.0, 0.4, 0.8])
    assert curve["t_median_m"] == pytest.approx([0.2, 0.1, 0.1])


def test_variant_names_and_labels_come_from_one_options_object():
    from distillpose_jax.pnp.solve import PnPSettings
    from distillpose_jax.localize_options import LocalizeOptions as O

    assert variant_name("L1 (PL+PA+H)") == "L1 (PL+PA+H)"
    assert variant_name("L1 (PL+PA+H)", O(head_step=0.5)) == "L1 (PL+PA+H), half step"
    assert variant_name("L1 (PL+PA+H)", O(head_step=0.3, gate=0.1)) == "L1 (PL+PA+H), step 0.3, gated"
    assert variant_name("L1 (PL+PA+H)", O(top_k=10)) == "L1 (PL+PA+H), top-10 fusion"
    pnp = O(refine="pnp", pnp=PnPSettings(candidates=4, second_pass=False))
    assert variant_name("L1 (PL+PA+H)", pnp, "triangulated points") == \
        "L1 (PL+PA+H), PnP on triangulated points (4 candidates, one pass)"
    assert variant_name("L1 (PL+PA+H)", O(refine="pnp", pnp=PnPSettings(ransac_seed=3))) == \
        "L1 (PL+PA+H), PnP on database depth (RANSAC draw 3)"
    assert variant_name("L1 (PL+PA+H)", O(refine="pnp", pnp=PnPSettings(correction_frames=0)), "triangulated points") == \
        "L1 (PL+PA+H), PnP on triangulated points (no correction)"
    assert variant_name("L1 (PL+PA+H)", O(refine="pnp", pnp=PnPSettings(guided_rounds=()))) == \
        "L1 (PL+PA+H), PnP on database depth (guided none)"
    assert variant_name("L1 (PL+PA+H)", O(refine="pnp", pnp=PnPSettings(guided_frames=3))) == \
        "L1 (PL+PA+H), PnP on database depth (guided on 3 frames)"
    assert variant_name("L1 (PL+PA+H)", O(refine="pnp", pnp=PnPSettings(ransac="classic"))) == \
        "L1 (PL+PA+H), PnP on database depth (classic RANSAC)"
    # the labels an evaluation records (its results' sources): the values other than the paper's
    assert O().settings_text() == [] and O(head_step=0.5).settings_text() == ["head_step=0.5"]
    assert pnp.settings_text() == ["refine=pnp", f"refine_settings={pnp.pnp!r}"]
    with pytest.raises(LocalizeError, match="PnP candidates must be an integer >= 1, got 0"):
        O(refine="pnp", pnp=PnPSettings(candidates=0)).check()


@pytest.mark.parametrize("member,value,message", [
    ("descriptors", lambda d: d.descriptors.astype(np.int64), "descriptors must be floating point, got int64"),
    ("descriptors", lambda d: d.descriptors.astype(bool), "descriptors must be floating point, got bool"),
    ("descriptors", lambda d: d.descriptors.astype(np.complex64), "descriptors must be floating point, got complex64"),
    ("t", lambda d: d.t.astype(np.int32), "t must be floating point, got int32"),
    ("descriptors", lambda d: d.descriptors * 1e38, "descriptors reach .* beyond 1e\\+06: not a database of this project"),
    ("t", lambda d: d.t + 1e300, "t reach 1e\\+300 m, beyond 100000 m"),
])
def test_database_members_are_checked_by_type_and_range(model, db, tmp_path, member, value, message):
    path = db.save(tmp_path / "db.npz")
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    members[member] = value(db)
    np.savez(tmp_path / "bad.npz", **members)
    with pytest.raises(LocalizeError, match=f"bad.npz: {message}"):
        Database.load(tmp_path / "bad.npz", model)


def test_database_with_string_descriptors_or_an_object_member_is_one_line(model, db, tmp_path):
    path = db.save(tmp_path / "db.npz")
    with np.load(path) as z:
        members = {k: z[k] for k in z.files}
    np.savez(tmp_path / "s.npz", **{**members, "descriptors": np.array([["a"] * 64] * len(db))})
    with pytest.raises(LocalizeError, match="s.npz: descriptors must be floating point, got <U1"):
        Database.load(tmp_path / "s.npz", model)
    np.savez(tmp_path / "o.npz", **{**members, "t": np.array([{"x": 1}] * len(db), dtype=object)})
    with pytest.raises(LocalizeError, match="o.npz: not a distillpose database"):
        Database.load(tmp_path / "o.npz", model)
