"""A localizer from a capture with no training: a geometric database (no model), its answers, its files and the
commands that build and use it."""

import json

import cv2
import numpy as np
import pytest

from distillpose_jax.data.cameras import CaptureCamera, Intrinsics, intrinsics_from_dict, read_camera_file
from distillpose_jax.data.sevenscenes import DatasetError, load_color, load_scene
from distillpose_jax.infra.errors import ConfigError
from distillpose_jax.inference import Database, Localizer, LocalizeError, build_database, localize
from distillpose_jax.pnp import solve
from distillpose_jax.inference.database import NO_MODEL
from distillpose_jax.inference.pose_files import PoseRow, colmap_texts, tum_lines


@pytest.fixture(scope="module")
def real(sample_root):
    return load_scene(sample_root, "redkitchen")


@pytest.fixture(scope="module")
def geo_db(real):
    return build_database(None, real.train, geometry=real, progress=False)


def errors(pose, frame):
    return np.linalg.norm(pose.t - frame.t), np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(pose.q, frame.q))))))


def test_a_database_without_a_model_localizes_by_pnp_and_says_where_it_cannot(real, geo_db, tmp_path):
    """No descriptors, the geometry alone; saved and loaded without a model. Every test frame: PnP's pose where it
    has the inliers (within 15 cm of the truth), else the retrieved frame's pose marked 'retrieved', inliers 0 and
    the inliers PnP did find; the same poses as ``solve.refine`` (the path a model's database takes)."""
    assert geo_db.descriptors.shape == (len(real.train), 0) and geo_db.fingerprint == NO_MODEL and not geo_db.learned
    db = Database.load(geo_db.save(tmp_path / "geo.npz"))
    assert db.geometry.source == geo_db.geometry.source and db.data == geo_db.data and db.model is None
    images = [load_color(f.color_path) for f in real.test]
    poses = [localize(img, db) for img in images]
    minimum = solve.PnPSettings().for_points(db.geometry.point_kind).min_inliers
    assert {p.source for p in poses} <= {"pnp", "retrieved"} and sum(p.source == "pnp" for p in poses) >= 4
    for p, f in zip(poses, real.test):
        if p.source == "pnp":
            assert p.inliers == p.found >= minimum and errors(p, f)[0] < 0.15
        else:
            assert p.inliers == 0 and 0 <= p.found < minimum
            np.testing.assert_allclose(p.t, db.t[p.index], atol=1e-6)
        assert p.confidence is None and p.distance is None and p.name == db.names[p.index]
    stack = Localizer(None, db)(np.stack(images))
    assert list(stack.source) == [p.source for p in poses] and stack.t.shape == (len(images), 3)
    t, _, n = solve.refine(images, np.stack([f.t for f in real.test]), np.stack([f.q for f in real.test]),
                               db.geometry, db.t, db.q)
    solved = stack.source == "pnp"
    np.testing.assert_array_equal(n > 0, solved)
    np.testing.assert_allclose(t[solved], stack.t[solved], atol=1e-5)


def test_the_refusals_of_a_database_without_a_model(real, geo_db, tmp_path):
    with pytest.raises(LocalizeError, match=r"^a database without a model is geometric: give the frames' scene, "
                                            r"geometry=scene$"):
        build_database(None, real.train)
    image = load_color(real.test[1].color_path)
    with pytest.raises(LocalizeError, match=r"^a database without a model localizes by PnP alone; top_k need the "
                                            r"paper's model \(build the database with one\)$"):
        localize(image, geo_db, top_k=2)
    plain = Database(np.zeros((3, 4), np.float32), geo_db.t[:3], geo_db.q[:3], geo_db.names[:3], "redkitchen", "abc")
    with pytest.raises(LocalizeError, match=r"^a database without geometry needs its model"):
        Localizer(None, plain)
    # a file that says 'no model' but holds descriptors, or no geometry, is not one
    path = tmp_path / "bad.npz"
    Database(np.zeros((3, 4), np.float32), plain.t, plain.q, plain.names, "redkitchen", NO_MODEL).save(path)
    with pytest.raises(LocalizeError, match=r"bad.npz: a database without a model holds geometry and no descriptors, "
                                            r"this one has 4-d descriptors and no geometry$"):
        Database.load(path)


def test_a_geometry_block_of_the_same_frames_is_reused_and_of_others_rebuilt(real, geo_db):
    again = build_database(None, real.train, geometry=real, progress=False, reuse=geo_db)
    assert again.geometry is geo_db.geometry
    fewer = build_database(None, real.train[:-1], geometry=real, progress=False, reuse=geo_db)
    assert fewer.geometry is not geo_db.geometry and len(fewer.geometry) == len(real.train) - 1


def test_tum_and_colmap_files_of_the_poses(real, tmp_path):
    """A TUM line per pose (its timestamp the file's own where that is a number); a COLMAP text model that
    pycolmap reads back, world-to-camera, its cameras as the images have them (a distorted one as OPENCV)."""
    f0, f1 = real.test[:2]
    lens = CaptureCamera("OPENCV", Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480), (("k1", -0.05),))
    rows = [PoseRow("photos/1305031102.175304.png", f0.t, f0.q, Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)),
            PoseRow("photos/IMG_0001.jpg", f1.t, f1.q, lens)]
    lines = tum_lines(rows)
    assert lines[1].split()[0] == "1305031102.175304" and lines[2].split()[0] == "1"
    values = np.array(lines[1].split()[1:], float)
    np.testing.assert_allclose(values[:3], f0.t, atol=1e-8)
    np.testing.assert_allclose(values[[6, 3, 4, 5]], f0.q, atol=1e-8)  # qx qy qz qw
    pycolmap = pytest.importorskip("pycolmap")
    for name, text in colmap_texts(rows).items():
        (tmp_path / name).write_text(text)
    rec = pycolmap.Reconstruction(str(tmp_path))
    by_name = {im.name: im for im in rec.images.values()}
    for r in rows:
        c2w = np.linalg.inv(np.vstack([by_name[r.image].cam_from_world().matrix(), [0, 0, 0, 1]]))
        np.testing.assert_allclose(c2w[:3, 3], r.t, atol=1e-6)
    models = sorted(c.model.name for c in rec.cameras.values())
    assert models == ["OPENCV", "PINHOLE"]


def test_a_capture_camera_undistorts_as_opencv_projects_and_is_checked():
    """The undistortion map sends each pinhole pixel to where the lens put the ray (cv2.projectPoints with the
    distortion); the record round-trips; a lens that is not one is refused in one line."""
    cam = CaptureCamera("OPENCV", Intrinsics(600.0, 600.0, 330.0, 235.0, 640, 480), (("k1", -0.12), ("k2", 0.03)))
    assert CaptureCamera.from_dict(json.loads(json.dumps(cam.to_dict())), "x") == cam
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.4, 0.4, (50, 2)), np.ones(50)]
    distorted = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.raw.K, cam.distortion)[0][:, 0]
    pin = cam.pinhole
    uv = np.round(pts[:, :2] * [pin.fx, pin.fy] + [pin.cx, pin.cy]).astype(int)
    back = np.stack([cam.maps[0][uv[:, 1], uv[:, 0]], cam.maps[1][uv[:, 1], uv[:, 0]]], 1)
    rounded = cv2.projectPoints(np.c_[(uv - [pin.cx, pin.cy]) / [pin.fx, pin.fy], np.ones(50)], np.zeros(3), np.zeros(3),
                                cam.raw.K, cam.distortion)[0][:, 0]
    np.testing.assert_allclose(back, rounded, atol=0.05)
    assert np.abs(distorted - rounded).max() < 2.0
    img, used = solve.query_view(np.zeros((960, 1280, 3), np.uint8), cam)  # a photo at twice the size
    assert img.shape == (960, 1280, 3) and used.width == 1280 and used.fx == pytest.approx(2 * pin.fx, rel=1e-3)
    with pytest.raises(DatasetError, match=r"^OPENCV camera: distortion k1=1e\+06 is not a lens this project can "
                                           r"undistort \(coefficients k1, k2, p1, p2, k3, k4, k5, k6, each within \|1\|\)$"):
        CaptureCamera("OPENCV", cam.raw, (("k1", 1e6),))


def test_a_principal_point_outside_the_image_is_refused(tmp_path):
    with pytest.raises(DatasetError, match=r"^cam.json: the principal point \(5000, -3000\) lies outside the 640x480 "
                                           r"image \(cx in \[0, width\], cy in \[0, height\]\)$"):
        intrinsics_from_dict({"fx": 500, "fy": 500, "cx": 5000, "cy": -3000, "width": 640, "height": 480}, "cam.json")
    path = tmp_path / "lens.json"
    path.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480,
                                "model": "OPENCV", "coeffs": {"k1": -0.1}}))
    assert isinstance(read_camera_file(path), CaptureCamera)


def test_build_db_and_localize_without_a_workdir(real, sample_root, tmp_path, capsys):
    """The commands a user without a trained model runs: build-db --data (no --workdir), then localize --db with
    --json, --tum and --colmap; an image PnP cannot place is said to be not localized, and gets no pose file."""
    from distillpose_jax.cli import build_db as build_db_cli
    from distillpose_jax.cli import localize as localize_cli

    out = tmp_path / "geo.npz"
    build_db_cli.main(["--data", str(sample_root), "--scene", "redkitchen", "--out", str(out)])
    said = capsys.readouterr().out
    assert f"wrote {out}: {len(real.train)} frames, geometric (no model)" in said and f"next: bin/localize --db {out}" in said
    images = [f.color_path for f in real.test]
    localize_cli.main(["--db", str(out), "--json", str(tmp_path / "p.json"), "--tum", str(tmp_path / "p.tum"),
                       "--colmap", str(tmp_path / "model"), "--pose-dir", str(tmp_path / "poses"), *images])
    said = capsys.readouterr().out
    doc = json.loads((tmp_path / "p.json").read_text())
    done = [d for d in doc if d["localized"]]
    assert len(done) >= 4 and all(d["source"] == "pnp" and d["inliers"] > 0 and "confidence" not in d for d in done)
    for d in doc:
        assert d["camera"] == "the database's pinhole camera (fx=525.0)" and d["neighbour_source"] == d["neighbour"]
        if not d["localized"]:
            assert d["inliers"] == 0 and d["source"] == "retrieved"
            assert f"{d['image']}: NOT LOCALIZED: PnP found {d['pnp_inliers_found']} inliers, fewer than the 30 it needs" in said
    assert f"localized {len(done)} of {len(images)} images by PnP" in said
    assert len([ln for ln in (tmp_path / "p.tum").read_text().splitlines() if not ln.startswith("#")]) == len(done)
    assert (tmp_path / "model" / "images.txt").read_text().count(".color.png") == len(done)
    assert len(list((tmp_path / "poses").iterdir())) == len(done)


def test_the_commands_refuse_model_options_without_a_model(sample_root, tmp_path):
    from distillpose_jax.cli import build_db as build_db_cli
    from distillpose_jax.cli import localize as localize_cli

    with pytest.raises(ConfigError, match=r"^without --workdir give --data ROOT: the dataset"):
        build_db_cli.main(["--scene", "redkitchen", "--out", str(tmp_path / "x.npz")])
    with pytest.raises(ConfigError, match=r"^--encoder, --batch-size: options of the model's descriptors; without "
                                          r"--workdir the database is geometric"):
        build_db_cli.main(["--data", str(sample_root), "--scene", "redkitchen", "--out", str(tmp_path / "x.npz"),
                           "--encoder", "onnx", "--batch-size", "8"])
    with pytest.raises(DatasetError, match=r"has no scene 'kitchen' \(its scenes: redkitchen\)$"):
        build_db_cli.main(["--data", str(sample_root), "--scene", "kitchen", "--out", str(tmp_path / "x.npz")])
    with pytest.raises(LocalizeError, match=r"^--top-k: options of the paper's localizer; give --workdir"):
        localize_cli.main(["--db", str(tmp_path / "x.npz"), "--top-k", "3", "q.png"])
    plain = tmp_path / "plain.npz"
    Database(np.zeros((2, 4), np.float32), np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), ["a", "b"], "s", "abc").save(plain)
    with pytest.raises(LocalizeError, match=r"plain.npz: has no geometry, so it needs its model: give --workdir"):
        localize_cli.main(["--db", str(plain), "q.png"])


def test_a_photo_as_the_capture_camera_took_it_is_undistorted(real, geo_db, tmp_path, capsys):
    """A database that records the capture's lens: a file named as an imported frame is taken as undistorted, any
    other photo is undistorted with the lens first (``--query-camera auto``), and each says which camera it was."""
    import dataclasses

    from distillpose_jax.cli import localize as localize_cli

    lens = CaptureCamera("OPENCV", real.color_camera, (("k1", -0.02),))
    db = dataclasses.replace(geo_db, geometry=dataclasses.replace(geo_db.geometry, capture=lens))
    path = db.save(tmp_path / "lens.npz")
    assert Database.load(path).geometry.capture == lens
    photo = tmp_path / "IMG_0001.png"
    cv2.imwrite(str(photo), cv2.imread(real.test[2].color_path))
    localize_cli.main(["--db", str(path), "--json", str(tmp_path / "p.json"), real.test[2].color_path, str(photo)])
    doc = json.loads((tmp_path / "p.json").read_text())
    assert [d["camera"] for d in doc] == ["the database's pinhole camera (fx=525.0)", "the capture's OPENCV camera, undistorted"]
    localize_cli.main(["--db", str(path), "--json", str(tmp_path / "u.json"), "--query-camera", "undistorted", str(photo)])
    assert json.loads((tmp_path / "u.json").read_text())[0]["camera"] == "the database's pinhole camera (fx=525.0)"


@pytest.mark.parametrize("intrinsics, message", [
    ([525, 525, 320, 240, 0.5, 480], "width must be a whole number of pixels, got 0.5"),
    ([525, 525, 5000, -3000, 640, 480], "the principal point (5000, -3000) lies outside the 640x480 image"),
    ([525, 525, 320, 240, 1e300, 480], "width must be a finite number of pixels within 1e+06, got 1e+300"),
])
def test_a_database_camera_that_cannot_be_right_is_refused_on_load(geo_db, tmp_path, intrinsics, message):
    """Once a ZeroDivisionError or OverflowError in bin/localize and onnx_localize.py: one line naming the file."""
    path = geo_db.save(tmp_path / "db.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta["geometry"]["intrinsics"] = intrinsics
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(LocalizeError) as e:
        Database.load(tmp_path / "bad.npz")
    assert str(e.value).startswith(f"{tmp_path / 'bad.npz'}: geometry intrinsics: {message}")


def test_pictures_of_each_localized_photo(real, sample_root, tmp_path, capsys):
    """``--pictures``: per image its matches picture (most matches of a localized photo explained by its pose, the
    database frame beside it) and its scene picture, as PNGs; the matches a wrong pose explains are few."""
    from distillpose_jax.cli import build_db as build_db_cli
    from distillpose_jax.cli import localize as localize_cli
    from distillpose_jax.eval import pictures, scene3d

    out = tmp_path / "geo.npz"
    build_db_cli.main(["--data", str(sample_root), "--scene", "redkitchen", "--out", str(out)])
    images = [f.color_path for f in real.test[2:4]]
    localize_cli.main(["--db", str(out), "--pictures", str(tmp_path / "pics"), *images])
    names = sorted(p.name for p in (tmp_path / "pics").iterdir())
    interactive = ["scene.html"] if scene3d.available() else []  # plotly: the test and viz extras
    assert names == [".distillpose-output", "frame-000002.color.matches.png", "frame-000002.color.scene.png",
                     "frame-000003.color.matches.png", "frame-000003.color.scene.png", *interactive]
    assert ("and scene.html (interactive 3-D, opens offline)" in capsys.readouterr().out) == bool(interactive)
    for name in names[1:5]:
        img = cv2.imread(str(tmp_path / "pics" / name))
        assert img is not None and img.shape[0] > 300
    assert cv2.imread(str(tmp_path / "pics" / names[1])).shape[1] > 1000  # the query beside the database frame
    db = Database.load(out)
    p = localize(load_color(images[0]), db)
    assert p.source == "pnp"
    _, _, ok = pictures.explained_matches(load_color(images[0]), db.geometry.intrinsics, p.t, p.q, db.geometry, p.index)
    assert ok.mean() > 0.5
    _, _, wrong = pictures.explained_matches(load_color(images[0]), db.geometry.intrinsics, p.t + [0.5, 0, 0], p.q,
                                             db.geometry, p.index)
    assert wrong.sum() < 0.2 * ok.sum()


def test_an_output_that_is_an_input_is_refused(real, sample_root, geo_db, tmp_path):
    """``--json photo.png`` would have replaced the photo with JSON; ``build-db --out`` a frame of the data too."""
    from distillpose_jax.cli import build_db as build_db_cli
    from distillpose_jax.cli import localize as localize_cli

    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), cv2.imread(real.test[2].color_path))
    before = photo.read_bytes()
    db = geo_db.save(tmp_path / "db.npz")
    with pytest.raises(ConfigError, match=r"photo.png: --json names one of the command's inputs; give a file of its own$"):
        localize_cli.main(["--db", str(db), "--json", str(photo), str(photo)])
    with pytest.raises(ConfigError, match=r"db.npz: --tum names one of the command's inputs"):
        localize_cli.main(["--db", str(db), "--tum", str(db), str(photo)])
    assert photo.read_bytes() == before
    frame = real.train[0].color_path
    with pytest.raises(ConfigError, match=r"--out names one of the command's inputs"):
        build_db_cli.main(["--data", str(sample_root), "--scene", "redkitchen", "--out", frame])


def test_the_capture_camera_asked_of_a_database_without_a_lens_is_refused(geo_db, tmp_path):
    from distillpose_jax.cli import localize as localize_cli

    db = geo_db.save(tmp_path / "db.npz")
    with pytest.raises(LocalizeError, match=r"db.npz: --query-camera capture: the database records no lens"):
        localize_cli.main(["--db", str(db), "--query-camera", "capture", "q.png"])


def test_one_progress_bar_per_long_piece_of_work_counted_in_frames(capsys):
    """Encoding a database: a bar counted in frames where there are several batches, none for a single batch
    (the study once showed 21 bars of total 1)."""
    from distillpose_jax.inference.database import encode_frames

    class Model:  # the encoder's contract only: a size and a batch -> descriptors
        image_size = 8

        def embed_many(self, x):
            return np.zeros((len(x), 4), np.float32)

    images = np.zeros((5, 8, 8, 3), np.uint8)
    assert encode_frames(Model(), images, False, "s", 64, True, None, "jax").shape == (5, 4)
    assert "building database" not in capsys.readouterr().err
    encode_frames(Model(), images, False, "s", 2, True, None, "jax")
    err = capsys.readouterr().err
    assert "building database s" in err and "5/5" in err and "frame" in err
