"""Localization and evaluation with trained tiny models (session fixtures train them once)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from reference import assert_localize_matches_reference

from distillpose_jax import Database, build_database, load_model, localize
from distillpose_jax.infra import atomic
from distillpose_jax.data import load_color
from distillpose_jax.data.sevenscenes import load_scene
from distillpose_jax.inference import LocalizeError, Localizer, localize_ensemble

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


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


def test_localize_matches_the_slow_reference(model, db, scene):
    assert db.descriptors.shape == (len(scene.train), 64)
    single, batched = assert_localize_matches_reference(model, db, [load_color(f.color_path) for f in scene.test[:5]])
    assert single.t.shape == (3,) and batched.t.shape == (5, 3)


def test_localize_ensemble_is_the_mean_of_its_members(model, db, pretrained, scene):
    from scipy.spatial.transform import Rotation

    m1 = load_model(pretrained, layer=1)
    db1 = build_database(m1, scene.train, progress=False, batch_size=8)
    stack = np.stack([load_color(f.color_path) for f in scene.test[:4]])
    a, b = localize(stack, db), localize(stack, db1)
    e = localize_ensemble(stack, [db, db1])
    np.testing.assert_allclose(e.t, (a.t + b.t) / 2, atol=1e-6)
    np.testing.assert_allclose(e.neighbour_t, (a.neighbour_t + b.neighbour_t) / 2, atol=1e-6)
    for i in range(4):  # the slow reference: scipy's rotation mean of the two members
        ref = Rotation.from_quat(np.stack([a.q[i], b.q[i]])[:, [1, 2, 3, 0]]).mean().as_quat()[[3, 0, 1, 2]]
        assert min(np.abs(e.q[i] - ref).max(), np.abs(e.q[i] + ref).max()) < 1e-5
    assert e.index.shape == (4, 2) and e.distance.shape == (4, 2)
    np.testing.assert_array_equal(e.index, np.stack([a.index, b.index], -1))
    assert e.name[0] == [a.name[0], b.name[0]]
    members = [Localizer(model, db), Localizer(m1, db1)]  # set up once: the same answer as the databases
    for field in ("t", "q", "index", "distance", "neighbour_t"):
        np.testing.assert_array_equal(getattr(localize_ensemble(stack, members), field), getattr(e, field))
    one = localize_ensemble(stack[0], [db, db1])
    assert one.t.shape == (3,) and one.index.shape == (2,) and len(one.name) == 2
    alone = localize_ensemble(stack, [db])
    np.testing.assert_allclose(alone.t, a.t, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(alone.q * a.q, -1)), 1.0, atol=1e-6)
    with pytest.raises(LocalizeError, match=r"^an ensemble needs at least one database$"):
        localize_ensemble(stack, [])


def test_pnp_refine_through_localize_and_its_refusals(model, db, sample_root, tmp_path):
    """``refine='pnp'`` against a database with geometry (saved and loaded) of real 7-Scenes frames: the paper's
    nearest neighbour and confidence unchanged, the pose PnP's where it has 30 inliers and the head's elsewhere;
    refused without geometry and for NN-Net."""
    real = load_scene(sample_root, "redkitchen")
    plain_db = build_database(model, real.train, progress=False, batch_size=8)
    geo_db = build_database(model, real.train, progress=False, batch_size=8, geometry=real)
    assert geo_db.geometry is not None and len(geo_db.geometry) == len(real.train)
    assert geo_db.geometry.point_kind == "database depth"
    geo_db = Database.load(geo_db.save(tmp_path / "db.npz"), model)
    stack = np.stack([load_color(f.color_path) for f in real.test])
    plain = localize(stack, plain_db)
    refined = localize(stack, geo_db, refine="pnp")
    np.testing.assert_array_equal(refined.index, plain.index)
    np.testing.assert_allclose(refined.confidence, plain.confidence, rtol=1e-6)
    assert refined.inliers.shape == (len(real.test),) and refined.inliers.dtype.kind == "i" and refined.inliers.max() >= 30
    kept = refined.inliers < 30
    np.testing.assert_allclose(refined.t[kept], plain.t[kept], rtol=1e-6, atol=1e-6)
    one = localize(stack[0], geo_db, refine="pnp")
    assert one.t.shape == (3,) and int(one.inliers) == int(refined.inliers[0])
    with pytest.raises(LocalizeError, match=r"refine='pnp' needs a database with geometry \(bin/build-db --geometry"):
        localize(stack, db, refine="pnp")
    with pytest.raises(LocalizeError, match="refine must be None or 'pnp', got 'sift'"):
        localize(stack, geo_db, refine="sift")
    with pytest.raises(LocalizeError, match="head_step, gate, top_k and refine are variants of method 'distillpose'"):
        localize(stack, geo_db, method="nnnet", refine="pnp")
    with pytest.raises(LocalizeError, match="refine='pnp' localizes with one model and its database, not an ensemble"):
        localize_ensemble(stack, [geo_db, geo_db], refine="pnp")


def test_nnnet_method_runs_through_localize(pretrained, scene):
    m4 = load_model(pretrained, layer=4)
    db4 = build_database(m4, scene.train, progress=False, batch_size=8)
    p = localize(load_color(scene.test[0].color_path), db4, method="nnnet")
    assert p.t.shape == (3,) and np.all(np.isfinite(p.t)) and abs(np.linalg.norm(p.q) - 1) < 1e-5


def test_evaluate_json_schema(pretrained, finetuned, tmp_path):
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, str(ROOT / "bin" / "evaluate"), "--pretrain", str(pretrained), "--layer", "1,4",
                        "--finetune", str(finetuned), "--head-step", "0.5", "--gate", "0.2", "--top-k", "3", "--refine", "pnp",
                        "--ensemble", str(finetuned), str(finetuned), "--json", str(out), "--plots", str(tmp_path / "plots"),
                        "--tensorboard", str(tmp_path / "tb")], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Information Retrieval Median Localization Error" in r.stdout and "| L1 (PL+PA+H) |" in r.stdout
    doc = json.loads(out.read_text())
    names = [row["name"] for row in doc["rows"]]
    # the tiny 80x60 renders give ORB no keypoints: the PnP row is left out, and said so, not the head's numbers
    assert names == ["NN-Net (ours)", "L1 (PL)", "L4 (PL)", "L1 (PL+PA+H)", "L1 (PL+PA+H), half step",
                     "L1 (PL+PA+H), gated", "L1 (PL+PA+H), top-3 fusion", "L1 (PL+PA+H), ensemble of 2", "Thumbnail (floor)"]
    assert "left out: scene synth00: geometry: 24 frames, 0 ORB keypoints" in r.stderr
    single, twice = doc["rows"][3], doc["rows"][7]  # an ensemble of one model twice is that model
    assert twice["kind"] == "ensemble"
    for part in ("retrieval", "regression"):
        for k in ("t_median_m", "r_median_deg"):
            np.testing.assert_allclose(twice["average"][part][k], single["average"][part][k], rtol=1e-5, atol=1e-6)
    for row in doc["rows"]:
        assert set(row["scenes"]) == set(doc["scenes"]) == {"synth00", "synth01"}
        for s in row["scenes"].values():
            for part in ("retrieval", "regression"):
                assert set(s[part]) == {"t_median_m", "r_median_deg"} and all(np.isfinite(list(s[part].values())))
            assert set(s["thresholds"]) == {"5cm_5deg", "10cm_10deg", "25cm_10deg"}
        np.testing.assert_allclose(row["average"]["regression"]["t_median_m"],
                                   np.mean([s["regression"]["t_median_m"] for s in row["scenes"].values()]))
    assert (tmp_path / "plots" / "error_cdf.png").is_file() and (tmp_path / "plots" / "trajectory_synth00.png").is_file()
    assert (tmp_path / "plots" / "error_vs_rejection.png").is_file()
    # every learned row ranks its errors by confidence; the thumbnail has none
    for row in doc["rows"]:
        for s in row["scenes"].values():
            assert ("confidence" in s) == (row["kind"] != "thumbnail")
            if "confidence" in s:
                c = s["confidence"]
                assert c["kept_fraction"] == pytest.approx(round(0.8 * s["queries"]) / s["queries"])
                assert c["t_median_all_m"] == pytest.approx(s["regression"]["t_median_m"])
                assert len(s["rejection"]["t_median_m"]) == 10 and s["rejection"]["t_median_m"][0] == pytest.approx(c["t_median_all_m"])
    # the half step never moves farther from its neighbour than the head, and uses the same neighbour
    half = doc["rows"][4]
    assert half["average"]["retrieval"] == single["average"]["retrieval"]
    # TensorBoard's own reader sees the same figures and every plot as an image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"images": 0})
    events.Reload()
    tags = events.Tags()
    l1 = next(row for row in doc["rows"] if row["name"] == "L1 (PL+PA+H)")
    (ev,) = events.Scalars("L1_PL_PA_H/regression_t_median_m")
    np.testing.assert_allclose(ev.value, l1["average"]["regression"]["t_median_m"], rtol=1e-6)
    (ev,) = events.Scalars("L1_PL_PA_H/head_gain/better_fraction")
    np.testing.assert_allclose(ev.value, l1["average"]["head_gain"]["better_fraction"], rtol=1e-6)
    assert {"plots/error_cdf", "plots/head_scatter", "plots/trajectory_synth00"} <= set(tags["images"])
    (img,) = events.Images("plots/error_cdf")
    assert img.width > 100 and img.height > 100




def test_build_db_geometry_and_localize_refine_cli(finetuned, sample_root, tmp_path, capsys):
    """bin/build-db --geometry on real 7-Scenes frames, then bin/localize --refine pnp: the JSON carries each pose's
    inliers (in process); a query's own camera beside it is used, and one of another aspect is refused."""
    from distillpose_jax.cli import build_db as build_db_cli
    from distillpose_jax.cli import localize as localize_cli

    build_db_cli.main(["--workdir", str(finetuned), "--data", str(sample_root), "--scene", "redkitchen",
                       "--out", str(tmp_path / "db.npz"), "--geometry"])
    assert "frames from depth, 0 triangulated" in capsys.readouterr().out
    real = load_scene(sample_root, "redkitchen")
    images = [f.color_path for f in real.test[:2]]
    localize_cli.main(["--workdir", str(finetuned), "--db", str(tmp_path / "db.npz"), "--refine", "pnp",
                       "--json", str(tmp_path / "poses.json"), *images])
    assert "PnP inliers" in capsys.readouterr().out
    doc = json.loads((tmp_path / "poses.json").read_text())
    assert [d["image"] for d in doc] == images and all(isinstance(d["inliers"], int) for d in doc)
    with pytest.raises(LocalizeError, match="--refine localizes with one model and its database, not an ensemble"):
        localize_cli.main(["--workdir", str(finetuned), "--db", str(tmp_path / "db.npz"), "--workdir", str(finetuned),
                           "--db", str(tmp_path / "db.npz"), "--refine", "pnp", *images])
    # a centre crop is another camera: refused in one line for that image, the other still localized
    import cv2

    crop = tmp_path / "crop.color.png"
    cv2.imwrite(str(crop), cv2.imread(images[0])[:, 80:560])
    with pytest.raises(LocalizeError, match="1 of 2 images could not be localized"):
        localize_cli.main(["--workdir", str(finetuned), "--db", str(tmp_path / "db.npz"), "--refine", "pnp",
                           "--json", str(tmp_path / "crop.json"), str(crop), images[1]])
    err = capsys.readouterr().err
    assert "image 480x480 does not have its camera's aspect (640x480): give the query its own intrinsics" in err
    # ... unless it comes with its own camera (the crop's: the same focal, the principal point moved)
    atomic.write_json(tmp_path / "crop.intrinsics.json", {"fx": 525.0, "fy": 525.0, "cx": 240.0, "cy": 240.0,
                                                          "width": 480, "height": 480})
    localize_cli.main(["--workdir", str(finetuned), "--db", str(tmp_path / "db.npz"), "--refine", "pnp",
                       "--json", str(tmp_path / "crop.json"), str(crop)])
    assert json.loads((tmp_path / "crop.json").read_text())[0]["inliers"] >= 0
    with pytest.raises(LocalizeError, match="--intrinsics is the queries' camera for --refine pnp"):
        localize_cli.main(["--workdir", str(finetuned), "--db", str(tmp_path / "db.npz"), "--intrinsics",
                           str(tmp_path / "crop.intrinsics.json"), images[1]])
