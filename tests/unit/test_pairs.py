import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from distillpose_jax import geometry
from distillpose_jax.data import DatasetError, camnet, load_dataset, load_scene, mining
from distillpose_jax.data import pairs
from distillpose_jax.data.pipeline import (
    EpochSampler,
    ImageStore,
    PairSource,
    QuadSource,
    augment_images,
    padded_batches,
)

TINY_CAMNET = camnet.CamNetConfig(candidates=31, easy_min_overlap=0.3, medium_min_overlap=0.15,
                                  medium_min_rotation_deg=15.0, hard_min_overlap=0.01, hard_max_overlap=0.3, stride=4)


def test_released_format_round_trips_exactly(nnnet_sample, tmp_path):
    lst = pairs.read_nnnet_pairs(nnnet_sample)
    assert len(lst) == 298
    assert lst.db[0] == "/seq-03/frame-000204.color.png" and lst.scenes[0] == "stairs"
    out = tmp_path / "pairs.txt"
    pairs.write_nnnet_pairs(out, lst)
    assert out.read_text() == nnnet_sample.read_text()
    assert not pairs.scene_mapping_path(out).exists()  # 7-Scenes ids need no mapping file
    # The released list's relative poses are broad (the issue quotes a median |t| of about 0.96 m).
    assert 0.5 < np.median(np.linalg.norm(lst.t, axis=1)) < 1.5


def test_custom_scene_mapping_round_trip(tmp_path):
    lst = pairs.PairList(["/seq-01/frame-000001.color.png"], ["/seq-01/frame-000002.color.png"], ["myroom"],
                     np.array([[0.1, 0.2, 0.3]]), np.array([[1.0, 0, 0, 0]]))
    out = tmp_path / "p.txt"
    pairs.write_nnnet_pairs(out, lst)
    assert out.read_text().split()[2] == "0"
    assert pairs.read_nnnet_pairs(out).scenes == ["myroom"]


@pytest.mark.parametrize("line, message", [
    ("/a /b 0 1 2 3 1 0 0", r"p.txt:2: expected 10 columns"),
    ("/a /b 0 1 2 x 1 0 0 0", r"p.txt:2: scene id and pose columns must be numeric"),
    ("/a /b 0 1 2 3 1 1 0 0", r"p.txt:2: quaternion norm is 1.414214, not unit"),
    ("/a /b 9 1 2 3 1 0 0 0", r"p.txt:2: scene id 9 outside the mapping 0..6"),
])
def test_malformed_pair_lines(tmp_path, line, message):
    path = tmp_path / "p.txt"
    path.write_text("/a /b 0 1 2 3 1 0 0 0\n" + line + "\n")
    with pytest.raises(DatasetError, match=message):
        pairs.read_nnnet_pairs(path)


def test_released_labels_match_the_geometry_module(nnnet_sample, sample_root):
    """The convention check: released labels are t_q - t_db and q_db^-1 q_q (on the frames we have)."""
    scene = load_scene(sample_root, "redkitchen")
    lst = pairs.read_nnnet_pairs(nnnet_sample)
    with pytest.raises(DatasetError, match="names scene 'stairs', not in the dataset"):
        pairs.check_pairs_against(lst, {"redkitchen": scene}, nnnet_sample)
    # Our own labels for sample frames obey the same definition as the released list.
    a, b = scene.train[0], scene.train[5]
    t, q = pairs.pair_labels([a], [b])
    np.testing.assert_allclose(t[0], b.t - a.t, atol=1e-6)
    np.testing.assert_allclose(geometry.quat_to_rotmat(q[0]), a.pose[:3, :3].T @ b.pose[:3, :3], atol=2e-3)
    assert q[0, 0] >= 0


def test_pair_list_naming_a_missing_frame(tiny_synthetic):
    scenes = load_dataset(tiny_synthetic)
    lst = pairs.PairList(["/seq-01/frame-000001.color.png"], ["/seq-09/frame-000002.color.png"], ["synth00"],
                     np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(DatasetError, match=r"pair 1 names frame synth00/seq-09/frame-000002.color.png"):
        pairs.check_pairs_against(lst, scenes, "x.txt")


def test_generated_nnnet_pairs(tiny_synthetic, tmp_path):
    scenes = load_dataset(tiny_synthetic)
    cfg = mining.NNNetPairConfig(pairs_per_frame=3, candidates=31, min_overlap=0.1, stride=4)
    lst = mining.make_nnnet_pairs(scenes, cfg, progress=False)
    assert len(lst) > 50
    train_names = {s: {f.name for f in sc.train} for s, sc in scenes.items()}
    by = {s: sc.by_name() for s, sc in scenes.items()}
    for s, a, b in zip(lst.scenes, lst.db, lst.query):
        assert a in train_names[s] and b in train_names[s] and a != b
    assert np.all(lst.overlap >= cfg.min_overlap)
    # Labels agree with the geometry module, and the file round-trips to 1e-6.
    fa = [by[s][a] for s, a in zip(lst.scenes, lst.db)]
    fb = [by[s][b] for s, b in zip(lst.scenes, lst.query)]
    np.testing.assert_allclose(lst.t, np.stack([f.t for f in fb]) - np.stack([f.t for f in fa]), atol=1e-5)
    out = tmp_path / "gen.txt"
    pairs.write_nnnet_pairs(out, lst)
    back = pairs.read_nnnet_pairs(out)
    assert pairs.scene_mapping_path(out).is_file() and back.scenes == lst.scenes
    np.testing.assert_allclose(back.t, lst.t, atol=1e-6)
    # No near-duplicates: every pair moves or turns.
    rot = np.degrees(2 * np.arccos(np.clip(np.abs(lst.q[:, 0]), 0, 1)))
    assert not np.any((np.linalg.norm(lst.t, axis=1) < cfg.min_translation_m) & (rot < cfg.min_rotation_deg))


def test_near_pairs_add_close_partners_to_every_frame(tiny_synthetic):
    scenes = load_dataset(tiny_synthetic)
    base = mining.NNNetPairConfig(pairs_per_frame=3, candidates=31, min_overlap=0.1, stride=4)
    broad = mining.make_nnnet_pairs(scenes, base, progress=False)
    near_m = float(np.quantile(np.linalg.norm(broad.t, axis=1), 0.25))
    mixed = mining.make_nnnet_pairs(scenes, dataclasses.replace(base, near_pairs_per_frame=2, near_max_translation_m=near_m),
                                    progress=False)
    d_broad, d_mixed = np.linalg.norm(broad.t, axis=1), np.linalg.norm(mixed.t, axis=1)
    assert len(mixed) > len(broad)
    assert np.mean(d_mixed <= near_m) > np.mean(d_broad <= near_m) + 0.1  # the extra pairs are the close ones
    # no frame gets the same partner twice
    assert len(set(zip(mixed.scenes, mixed.db, mixed.query))) == len(mixed)



def test_holdout_view_keeps_test_frames_out_of_training_and_validation(tiny_synthetic):
    from distillpose_jax.data.resolve import holdout_view

    scenes = load_dataset(tiny_synthetic)
    assert holdout_view(scenes, 0.0) is scenes
    view = holdout_view(scenes, 0.25)
    for name, sc in scenes.items():
        v = view[name]
        test_names = {f.name for f in sc.test}
        assert not test_names & {f.name for f in v.train + v.test}  # real queries never seen
        assert {f.name for f in v.train} | {f.name for f in v.test} == {f.name for f in sc.train}
        for seq in {f.sequence for f in sc.train}:
            idx = sorted(f.index for f in sc.train if f.sequence == seq)
            held = sorted(f.index for f in v.test if f.sequence == seq)
            assert held == idx[len(idx) - int(np.ceil(0.25 * len(idx))):]  # the last quarter of each sequence
    cfg = mining.NNNetPairConfig(pairs_per_frame=1, candidates=31, min_overlap=0.1, stride=4)
    val = mining.make_nnnet_pairs(view, cfg, progress=False, query_split="test")
    train = mining.make_nnnet_pairs(view, cfg, progress=False)
    held = {(n, f.name) for n, sc in view.items() for f in sc.test}
    assert len(val) and all((s, q) in held and (s, d) not in held for s, d, q in zip(val.scenes, val.db, val.query))
    assert not any((s, a) in held or (s, b) in held for s, a, b in zip(train.scenes, train.db, train.query))


def test_quadruplet_thresholds_and_round_trip(tiny_synthetic, tmp_path):
    scenes = load_dataset(tiny_synthetic)
    quads, skipped = camnet.mine_camnet_quadruplets(scenes, TINY_CAMNET, progress=False)
    assert len(quads) > 10
    c = TINY_CAMNET
    lo = {k: np.minimum(quads.theta1[k], quads.theta2[k]) for k in pairs.KINDS}
    hi = {k: np.maximum(quads.theta1[k], quads.theta2[k]) for k in pairs.KINDS}
    assert np.all(lo["easy"] > c.easy_min_overlap) and np.all(quads.rotation_deg["easy"] < c.easy_max_rotation_deg)
    assert np.all(lo["medium"] > c.medium_min_overlap) and np.all(quads.rotation_deg["medium"] > c.medium_min_rotation_deg)
    assert np.all(lo["hard"] > c.hard_min_overlap) and np.all(hi["hard"] < c.hard_max_overlap)
    # Stored statistics agree with a fresh computation from the frames.
    by = {s: sc.by_name() for s, sc in scenes.items()}
    from distillpose_jax.data import load_depth
    for i in range(0, len(quads), 7):
        a, e = by[quads.scenes[i]][quads.anchor[i]], by[quads.scenes[i]][quads.partner["hard"][i]]
        intr = scenes[quads.scenes[i]].intrinsics
        th1 = float(geometry.frustum_overlap(load_depth(a.depth_path), a.pose, e.pose, intr.K, intr.image_size, c.stride))
        np.testing.assert_allclose(th1, quads.theta1["hard"][i], atol=1e-6)
        np.testing.assert_allclose(float(geometry.rotation_error_deg(a.q, e.q)), quads.rotation_deg["hard"][i], atol=1e-3)
    # Every anchor is accounted for: kept or reported as skipped.
    assert len(quads) + sum(s["anchors"] for s in skipped.values()) == sum(len(s.train) for s in scenes.values())
    out = tmp_path / "q.txt"
    pairs.write_quadruplets(out, quads)
    back = pairs.read_quadruplets(out)
    assert back.anchor == quads.anchor and back.partner == quads.partner
    np.testing.assert_allclose(back.theta2["medium"], quads.theta2["medium"], atol=1e-6)


def test_a_depth_free_scene_mines_pairs_and_quadruplets_from_poses(tiny_synthetic, tmp_path, capsys):
    import shutil

    shutil.copytree(tiny_synthetic / "synth00", tmp_path / "synth00")
    for p in (tmp_path / "synth00").glob("seq-*/*.depth.png"):
        p.unlink()
    scenes = load_dataset(tmp_path)
    quads, _ = camnet.mine_camnet_quadruplets(scenes, TINY_CAMNET, progress=False)
    assert len(quads) > 0
    err = capsys.readouterr().err  # the depth assumed is derived from the poses, and said so with its source
    depth = mining.assumed_depth(scenes["synth00"], 0.0)[0]
    assert (f"note: synth00: no depth, pose-based overlaps with an assumed depth of {depth:.3g} m (where the cameras' "
            "optical axes meet; --set nnnet.assumed_depth_m / camnet.assumed_depth_m overrides)") in err
    assert mining.assumed_depth(scenes["synth00"], 2.5) == (2.5, "the setting")
    lst = mining.make_nnnet_pairs(scenes, mining.NNNetPairConfig(candidates=20, min_overlap=0.1, stride=4), progress=False)
    assert len(lst) > 0
    # the assumed depth is the plane the overlaps are computed on: another plane, other overlaps
    far, _ = camnet.mine_camnet_quadruplets(scenes, dataclasses.replace(TINY_CAMNET, assumed_depth_m=6.0), progress=False)
    assert not np.allclose(far.theta1["easy"][:5], quads.theta1["easy"][:5]) or far.anchor != quads.anchor
    with pytest.raises(DatasetError, match="has no depth.png and no depth to assume was given"):
        mining.scene_depths(scenes["synth00"], 4, None, progress=False)


@pytest.fixture(scope="module")
def tiny_store(tiny_synthetic, tmp_path_factory):
    scenes = load_dataset(tiny_synthetic)
    return scenes, ImageStore(scenes, 32, cache_dir=tmp_path_factory.mktemp("imgcache"), progress=False)


def test_image_store_caches_resized_images(tiny_store):
    scenes, store = tiny_store
    f = scenes["synth01"].test[3]
    img = store.images[store.frames_rows([f])[0]]
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    import cv2

    from distillpose_jax.data import load_color
    np.testing.assert_array_equal(img, cv2.resize(load_color(f.color_path), (32, 32), interpolation=cv2.INTER_AREA))
    again = ImageStore(scenes, 32, cache_dir=store.path.parent, progress=False)
    assert again.path == store.path  # reused, not rebuilt


@pytest.mark.parametrize("frame", ["world", "camera"])
def test_swap_augmentation_inverts_labels(tiny_store, frame):
    scenes, store = tiny_store
    lst = mining.make_nnnet_pairs(scenes, mining.NNNetPairConfig(candidates=20, min_overlap=0.1, stride=4), progress=False)
    src = PairSource.from_pairs(store, lst, scenes, frame=frame, swap=True, seed=3)
    idx = np.arange(len(src))
    b = src.batch(idx, epoch=0)
    flipped = np.any(b["img_db"] != store.images[src.db_rows], axis=(1, 2, 3))
    assert 0 < flipped.sum() < len(idx)
    # Whatever the swap did, each label is exactly the relative pose of the images as presented.
    frames = {r: f for sc in scenes.values() for f in sc.train + sc.test for r in store.frames_rows([f])}
    rows_db = np.where(flipped, src.q_rows, src.db_rows)
    rows_q = np.where(flipped, src.db_rows, src.q_rows)
    for i in range(0, len(idx), 5):
        a, c = frames[rows_db[i]], frames[rows_q[i]]
        t, q = geometry.relative_pose(a.t, a.q, c.t, c.q, frame=frame)
        np.testing.assert_allclose(b["t"][i], t, atol=1e-4)
        assert float(geometry.rotation_error_deg(b["q"][i], q)) < 0.05


def test_quad_source_labels(tiny_store):
    scenes, store = tiny_store
    quads, _ = camnet.mine_camnet_quadruplets(scenes, TINY_CAMNET, progress=False)
    src = QuadSource.from_quadruplets(store, quads, scenes, swap=False)
    b = src.batch(np.arange(4), 0)
    assert b["images"].shape == (4, 4, 32, 32, 3)
    by = {s: sc.by_name() for s, sc in scenes.items()}
    a, m = by[quads.scenes[1]][quads.anchor[1]], by[quads.scenes[1]][quads.partner["medium"][1]]
    np.testing.assert_allclose(b["alpha"][1, 1], float(geometry.angular_distance(a.q, m.q)), atol=1e-6)
    np.testing.assert_allclose(b["d1"][1, 1], 1 - quads.theta1["medium"][1], atol=1e-6)
    np.testing.assert_allclose(b["t"][1, 1], m.t - a.t, atol=1e-5)


def test_sampler_is_reproducible_and_resumable():
    s = EpochSampler(103, 10, seed=5)
    assert s.steps_per_epoch == 10
    epoch0 = np.concatenate([s.indices(0, k) for k in range(10)])
    assert len(set(epoch0)) == 100  # no repeats inside an epoch; the tail of 3 is dropped
    assert not np.array_equal(s.indices(1, 0), s.indices(0, 0))
    # Resuming at global step 23 = epoch 2, step 3 gives exactly the batch an uninterrupted run sees.
    assert s.position(23) == (2, 3)
    np.testing.assert_array_equal(EpochSampler(103, 10, seed=5).indices(*s.position(23)), s.indices(2, 3))
    batches = list(padded_batches(7, 3))
    assert [m.sum() for _, m in batches] == [3, 3, 1]


def test_augmentation_is_deterministic_and_bounded():
    imgs = np.random.default_rng(0).integers(0, 256, (3, 2, 16, 16, 3)).astype(np.uint8)
    seeds = np.array([1, 2, 3], np.uint32)
    a = np.asarray(augment_images(seeds, imgs))
    b = np.asarray(augment_images(seeds, imgs))
    np.testing.assert_array_equal(a, b)
    assert a.shape == imgs.shape and a.min() >= 0 and a.max() <= 255
    c = np.asarray(augment_images(np.array([1, 2, 4], np.uint32), imgs))
    np.testing.assert_array_equal(a[:2], c[:2])
    assert not np.allclose(a[2], c[2])
    assert not np.allclose(a[0, 0], a[0, 1])  # each image of an example gets its own draw
    same = np.asarray(augment_images(seeds, imgs, jitter=0.0, blur_prob=0.0))
    np.testing.assert_allclose(same, imgs, atol=1e-3)  # no-op settings leave images untouched


def test_sampler_refuses_fewer_examples_than_one_batch():
    from distillpose_jax.data import DatasetError

    with pytest.raises(DatasetError, match="28 training examples are fewer than one batch of 32.*batch_size"):
        EpochSampler(28, 32)
    assert EpochSampler(32, 32).steps_per_epoch == 1


def test_camnet_thresholds_adapt_to_a_scene_without_medium_partners():
    from distillpose_jax.data.camnet import adapted_thresholds
    from distillpose_jax.data.camnet import CamNetConfig

    rng = np.random.default_rng(0)
    lo = rng.uniform(0.3, 0.9, (200, 50))
    rot = rng.uniform(0, 30, (200, 50))  # handheld: nothing rotated by 40 deg or more
    cfg = CamNetConfig(medium_min_rotation_deg=40.0)
    medium, easy = adapted_thresholds(lo, rot, cfg)
    m = np.max(np.where(lo > cfg.medium_min_overlap, rot, -np.inf), 1)
    assert np.mean(m > medium) >= cfg.min_anchor_fraction and medium < 40.0 and easy == min(30.0, medium)
    assert medium >= cfg.min_medium_rotation_deg
    # Enough medium partners: the configured thresholds stand; adapt=False always keeps them.
    assert adapted_thresholds(lo, rot + 40, cfg) == (40.0, 30.0)
    assert adapted_thresholds(lo, rot, CamNetConfig(medium_min_rotation_deg=40.0, adapt=False)) == (40.0, 30.0)


def test_pair_list_labels_are_checked_against_the_poses(tiny_synthetic):
    scenes = load_dataset(tiny_synthetic)
    train, test = scenes["synth00"].train, scenes["synth00"].test
    a, b = train[0], train[3]
    t, q = pairs.pair_labels([a, b], [b, a])
    good = pairs.PairList([a.name, b.name], [b.name, a.name], ["synth00"] * 2, t, q)
    pairs.check_pairs_against(good, scenes, "ok.txt", train_only=True)
    flipped = pairs.PairList(good.db, good.query, good.scenes, -t, q)
    with pytest.raises(DatasetError, match=r"flipped.txt: pair 1 \(synth00/seq-01/frame-000000.color.png -> .*\) has label "
                                           r"t = .*2 of 2 pairs disagree\): expected t = t_query - t_db"):
        pairs.check_pairs_against(flipped, scenes, "flipped.txt")
    swapped = pairs.PairList(good.query, good.db, good.scenes, t, q)  # img1 / img2 exchanged, labels kept
    with pytest.raises(DatasetError, match="swapped.txt: pair 1 "):
        pairs.check_pairs_against(swapped, scenes, "swapped.txt")
    on_test = pairs.PairList([a.name], [test[0].name], ["synth00"], *pairs.pair_labels([a], [test[0]]))
    pairs.check_pairs_against(on_test, scenes, "x.txt")  # fine for --read statistics
    with pytest.raises(DatasetError, match=r"names frame synth00/seq-03/frame-000000.color.png, which is not a training frame"):
        pairs.check_pairs_against(on_test, scenes, "train.txt", train_only=True)


def test_quadruplet_list_naming_a_missing_frame(tiny_synthetic, tmp_path):
    scenes = load_dataset(tiny_synthetic)
    quads, _ = camnet.mine_camnet_quadruplets({"synth00": scenes["synth00"]}, camnet.CamNetConfig(
        candidates=20, easy_min_overlap=0.1, medium_min_overlap=0.05, medium_min_rotation_deg=1.0, hard_min_overlap=0.0,
        hard_max_overlap=0.9, stride=4), progress=False)
    assert len(quads)
    pairs.check_quadruplets_against(quads, scenes, "q.txt", train_only=True)
    quads.partner["hard"][0] = "/seq-07/frame-000009.color.png"
    with pytest.raises(DatasetError, match=r"q.txt: quadruplet 1 names hard frame synth00/seq-07/frame-000009.color.png, "
                                           r"which is not a training frame"):
        pairs.check_quadruplets_against(quads, scenes, "q.txt", train_only=True)


def test_one_missing_depth_assumes_depth_for_that_frame_only(tiny_synthetic, tmp_path, capsys):
    """A capture with one absent depth PNG: that frame's overlaps use the assumed depth, every other frame its own
    depth, and a warning says so (printed without progress output too)."""
    import shutil

    from distillpose_jax.data.mining import (
        NNNetPairConfig,
        make_nnnet_pairs,
        scene_depths,
    )
    from distillpose_jax.data.sevenscenes import load_dataset

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    scenes = load_dataset(data)
    full = scene_depths(scenes["synth00"], 4, 2.0, progress=False)
    victim = scenes["synth00"].train[5]
    Path(victim.depth_path).unlink()
    scenes = load_dataset(data)
    part = scene_depths(scenes["synth00"], 4, 2.0, progress=False)
    assert np.all(part[5] == 2.0)
    np.testing.assert_array_equal(np.delete(part, 5, 0), np.delete(full, 5, 0))
    make_nnnet_pairs({"synth00": scenes["synth00"]}, NNNetPairConfig(stride=4, pairs_per_frame=1), progress=False)
    assert f"warning: synth00: 1 of {len(scenes['synth00'].train)} training frames have no depth.png" in capsys.readouterr().err


def test_quadruplet_names_with_spaces_round_trip(tmp_path):
    from distillpose_jax.data.pairs import (
        KINDS,
        Quadruplets,
        read_quadruplets,
        write_quadruplets,
    )

    q = Quadruplets(["my kitchen", "100%"], ["/seq-01/frame-000001.color.png"] * 2,
                    {k: ["/seq-01/frame-000002.color.png"] * 2 for k in KINDS},
                    {k: np.array([0.5, 0.6]) for k in KINDS}, {k: np.array([0.4, 0.3]) for k in KINDS},
                    {k: np.array([10.0, 20.0]) for k in KINDS})
    write_quadruplets(tmp_path / "q.txt", q)
    back = read_quadruplets(tmp_path / "q.txt")
    assert back.scenes == ["my kitchen", "100%"] and back.anchor == q.anchor and back.partner == q.partner


def test_a_scene_is_a_folder_name_not_a_path(tiny_synthetic):
    from distillpose_jax.data.sevenscenes import DatasetError, load_dataset

    for bad in ("../other/S", "..", "a/b"):
        with pytest.raises(DatasetError, match=f"{re.escape(bad)}: a scene is the name of a folder directly under"):
            load_dataset(tiny_synthetic, [bad])


def test_per_frame_cameras_give_the_overlaps_of_the_scene_camera(tiny_synthetic, tmp_path):
    """One sequence rewritten at half size with its own scaled camera: the frustum overlaps of every pair are
    exactly those of the original frames (the scaled camera maps back onto the scene's grid)."""
    import shutil

    from reference import rescale_sequence

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    original = load_dataset(tiny_synthetic)["synth00"]
    rescale_sequence(data / "synth00", "seq-01", 2)
    mixed = load_dataset(data)["synth00"]
    assert any(f.intrinsics is not None for f in mixed.train) and any(f.intrinsics is None for f in mixed.train)
    out = []
    for scene in (original, mixed):
        depths = mining.scene_depths(scene, 4, None, progress=False)
        out.append(mining.candidate_stats(scene, depths, np.random.default_rng(0), 20, 4, False))
    (cand_a, a1, a2, *_), (cand_b, b1, b2, *_) = out
    np.testing.assert_array_equal(cand_a, cand_b)
    np.testing.assert_allclose(b1, a1, atol=1e-6)
    np.testing.assert_allclose(b2, a2, atol=1e-6)


def test_per_frame_cameras_match_the_slow_native_reference(tiny_synthetic, tmp_path):
    """One sequence cropped (another principal point and field of view): mining's overlaps on the common grid
    equal the slow reference on each frame's own camera and size, for pairs within and across the cameras,
    and ignoring the frames' own cameras would not."""
    import dataclasses
    import shutil

    from reference import crop_sequence, slow_native_overlap

    data = tmp_path / "data"
    shutil.copytree(tiny_synthetic, data)
    crop_sequence(data / "synth00", "seq-01", 12, 8, 56, 44)
    scene = load_dataset(data)["synth00"]
    depths = mining.scene_depths(scene, 4, None, progress=False)
    cand, th1, th2, *_ = mining.candidate_stats(scene, depths, np.random.default_rng(0), 6, 4, False)
    probe = [(i, j) for i in range(0, len(scene.train), 3) for j in range(cand.shape[1])]
    ref1 = np.array([slow_native_overlap(scene, scene.train[i], scene.train[cand[i, j]], 4) for i, j in probe])
    ref2 = np.array([slow_native_overlap(scene, scene.train[cand[i, j]], scene.train[i], 4) for i, j in probe])
    got1 = np.array([th1[i, j] for i, j in probe])
    got2 = np.array([th2[i, j] for i, j in probe])
    cross = np.array([(scene.train[i].intrinsics is None) != (scene.train[cand[i, j]].intrinsics is None) for i, j in probe])
    assert cross.any() and (~cross).any() and ref1.std() > 0.05
    assert np.mean(np.abs(got1 - ref1)) < 0.03 and np.mean(np.abs(got2 - ref2)) < 0.03
    # the same frames read as if they had the scene's camera: clearly off
    plain = dataclasses.replace(scene, train=[dataclasses.replace(f, intrinsics=None) for f in scene.train])
    wrong = mining.candidate_stats(plain, depths, np.random.default_rng(0), 6, 4, False)[1]
    assert np.mean(np.abs(np.array([wrong[i, j] for i, j in probe]) - ref1)) > 2 * np.mean(np.abs(got1 - ref1))


def test_reference_grid_depth_keeps_every_sparse_point_and_resamples_dense():
    sparse = np.zeros((30, 40), np.float32)
    sparse[0, 0], sparse[29, 39], sparse[10, 20], sparse[10, 21] = 1.0, 2.0, 3.0, 2.5
    up = mining.reference_grid_depth(sparse, 80, 60, sparse=True)
    assert up.shape == (60, 80) and np.count_nonzero(up) == 4  # none lost, none invented
    assert up[0, 0] == 1.0 and up[58, 78] == 2.0 and up[20, 40] == 3.0 and up[20, 42] == 2.5  # u -> 2 u, as K
    down = mining.reference_grid_depth(sparse, 10, 15, sparse=True)
    assert np.count_nonzero(down) == 3 and down[5, 5] == 2.5  # two points in one pixel: the nearer
    dense = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(mining.reference_grid_depth(dense, 8, 6), np.repeat(np.repeat(dense, 2, 0), 2, 1))
    assert mining.reference_grid_depth(dense, 4, 3) is dense


def test_mined_lists_are_handed_to_the_stages_only_for_their_own_source(tiny_synthetic, tmp_path, monkeypatch):
    """bin/reproduce mines the quadruplets once and hands them to every fine-tuning: a stage whose data and
    settings are those they were mined from takes them (no second mining) and writes its copy with its source;
    another setting mines its own."""
    from distillpose_jax.config import apply_overrides, load_config
    from distillpose_jax.data.sevenscenes import data_fingerprint
    from distillpose_jax.train import stages

    cfg = load_config("tiny")
    calls = []
    real = camnet._mine_quadruplets
    monkeypatch.setattr(camnet, "_mine_quadruplets", lambda *a, **k: calls.append(1) or real(*a, **k))
    scenes = load_dataset(tiny_synthetic)
    lists = stages.mine_training_lists(cfg, tiny_synthetic, scenes)
    assert len(calls) == 1 and lists.nnnet is not None and len(lists.camnet[1]) > 0
    info = {"data": {"root": str(tiny_synthetic), "fingerprint": data_fingerprint(scenes)}}
    wd = tmp_path / "ft"
    wd.mkdir()
    quads = stages._quadruplets(cfg, wd, scenes, info, False, lists)
    assert len(calls) == 1 and quads is lists.camnet[1]
    assert pairs.read_quadruplets(wd / "camnet_quadruplets.txt").anchor == quads.anchor
    assert (wd / "camnet_quadruplets.txt.source.json").is_file() and (wd / "camnet_thresholds.json").is_file()
    other = apply_overrides(cfg, ["camnet.seed=5"])
    stages._quadruplets(other, tmp_path, scenes, info, False, lists)  # another setting: not the list handed over
    assert len(calls) == 2


def test_thresholds_relax_just_enough_and_never_tighten():
    x = np.array([0.9, 0.8, 0.7, 0.6, -np.inf])  # each anchor's best candidate overlap
    assert mining.relax(x, 0.5, 0.5, 0.05, above=True) == 0.5  # 4 of 5 pass already: unchanged
    t = mining.relax(x, 0.85, 0.6, 0.05, above=True)  # lowered until 3 of 5 pass
    assert t == 0.65 and np.mean(x > t) == 0.6
    assert mining.relax(x, 0.95, 0.6, 0.8, above=True) == 0.8  # never past its bound
    hi = np.array([0.95, 0.97, 0.99, np.inf])  # every candidate of a slow capture overlaps a lot
    assert mining.relax(hi, 0.85, 0.5, 0.98, above=False) == 0.98  # raised, capped at the bound


def test_nnnet_thresholds_adapt_to_a_capture_whose_frames_all_overlap(capsys, tiny_synthetic):
    cfg = mining.NNNetPairConfig(candidates=20, min_overlap=0.1, max_overlap=0.15, stride=4)
    scenes = load_dataset(tiny_synthetic)
    lst = mining.make_nnnet_pairs(scenes, cfg, progress=False)
    err = capsys.readouterr().err
    assert len(lst) > 0 and "NN-Net thresholds adapted to the scene: max_overlap 0.15 -> " in err
    assert "nnnet.adapt=false keeps them" in err
    with pytest.raises(DatasetError, match=r"synth00: no valid NN-Net pairs among \d+ frames x 20 candidates: \d+ overlap "
                                           r"by at least nnnet.min_overlap=0.1 both ways, 0 of those not both above "
                                           r"nnnet.max_overlap=0.1, 0 not near-duplicates"):
        mining.make_nnnet_pairs(scenes, dataclasses.replace(cfg, adapt=False, max_overlap=0.1), progress=False)
