"""Capture-format importers: round trips from a synthetic scene, and one clear error per bad input."""

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from distillpose_jax.data import DatasetError, load_dataset, load_depth, load_scene
from distillpose_jax.data.importers import (
    OPENGL_TO_OPENCV,
    associate,
    import_colmap,
    import_nerfstudio,
    import_tum,
)
from distillpose_jax.geometry import rotmat_to_quat


def _frames(tiny_synthetic):
    scene = load_dataset(tiny_synthetic)["synth00"]
    return scene, scene.train + scene.test


def _write_tum(scene, frames, d, jitter=0.004):
    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    rgb, dep, gt = ["# timestamp filename"], ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for k, f in enumerate(frames):
        t = 1000.0 + k / 30.0
        shutil.copyfile(f.color_path, d / "rgb" / f"{t:.6f}.png")
        raw = cv2.imread(str(f.depth_path), cv2.IMREAD_UNCHANGED).astype(np.float64)
        raw[raw == 65535] = 0
        cv2.imwrite(str(d / "depth" / f"{t + jitter:.6f}.png"), np.round(raw * 5).astype(np.uint16))  # 5000 / m
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + jitter:.6f} depth/{t + jitter:.6f}.png")
        w, x, y, z = np.asarray(rotmat_to_quat(f.pose[:3, :3]), np.float64)
        gt.append(f"{t - jitter:.6f} " + " ".join(f"{v:.9f}" for v in (*f.pose[:3, 3], x, y, z, w)))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (d / name).write_text("\n".join(lines) + "\n")


def test_associate_is_greedy_unique_and_tolerant():
    assert associate([0.0, 0.1, 0.2], [0.01, 0.105, 0.5], 0.02) == [(0, 0), (1, 1)]
    assert associate([0.0, 0.0008], [0.0006], 0.02) == [(1, 0)]  # closest wins, each entry once


def test_tum_round_trip(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames, tmp_path / "tum")
    report = import_tum(tmp_path / "tum", tmp_path / "root" / "mine", test_every=4,
                        intrinsics=(scene.intrinsics.fx, scene.intrinsics.fy, scene.intrinsics.cx, scene.intrinsics.cy))
    assert report["frames"] == len(frames) and not report["skipped"]
    back = load_scene(tmp_path / "root", "mine")
    order = back.train + back.test
    assert len(back.test) == len(frames) // 4
    imported = [f for f in sorted(order, key=lambda f: (f.sequence, f.index))]
    train_src = [f for k, f in enumerate(frames) if k % 4 != 3]
    test_src = [f for k, f in enumerate(frames) if k % 4 == 3]
    for src, dst in zip(train_src + test_src, imported):
        np.testing.assert_allclose(dst.pose, src.pose, atol=1e-6)
        np.testing.assert_array_equal(cv2.imread(str(dst.color_path)), cv2.imread(str(src.color_path)))
        np.testing.assert_allclose(load_depth(dst.depth_path), load_depth(src.depth_path), atol=1e-3)
    assert back.intrinsics == scene.intrinsics


def test_an_undecodable_colour_image_is_skipped_and_listed(tiny_synthetic, tmp_path):
    """A truncated image (here the first frame's, whose size the TUM importer reads) is a lost frame: skipped
    with the reason, the rest imported and numbered without a gap; all of them undecodable is one error."""
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames, tmp_path / "tum")
    first = sorted((tmp_path / "tum" / "rgb").iterdir())[0]
    first.write_bytes(first.read_bytes()[:40])
    intr = (scene.intrinsics.fx, scene.intrinsics.fy, scene.intrinsics.cx, scene.intrinsics.cy)
    report = import_tum(tmp_path / "tum", tmp_path / "root" / "mine", test_every=4, intrinsics=intr)
    assert report["frames"] == len(frames) - 1 == report["train"] + report["test"]
    assert report["skipped"] == [f"{first}: unreadable colour image"]
    back = load_scene(tmp_path / "root", "mine")
    assert sorted(f.index for f in back.train) == list(range(len(back.train)))
    np.testing.assert_allclose(back.train[0].pose, frames[1].pose, atol=1e-6)
    for f in (tmp_path / "tum" / "rgb").iterdir():
        f.write_bytes(b"not an image")
    with pytest.raises(DatasetError, match=re.escape(f"{tmp_path / 'tum'}: no colour image could be decoded; skipped: ")):
        import_tum(tmp_path / "tum", tmp_path / "root" / "none", test_every=4, intrinsics=intr)


def test_tum_bad_inputs(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    with pytest.raises(DatasetError, match=r"groundtruth.txt: not found \(a TUM RGB-D sequence has"):
        shutil.copytree(tmp_path / "tum", tmp_path / "nogt")
        (tmp_path / "nogt" / "groundtruth.txt").unlink()
        import_tum(tmp_path / "nogt", tmp_path / "o1")
    with pytest.raises(DatasetError, match=r"no colour image has a depth image within 0.001 s"):
        import_tum(tmp_path / "tum", tmp_path / "o2", max_difference=0.001)
    gt_path = tmp_path / "tum" / "groundtruth.txt"
    good = gt_path.read_text()
    rows = [line for line in good.splitlines() if line and not line.startswith("#")]
    stamp, *vals = rows[1].split()
    for text, message in ((good + f"{stamp} {' '.join(['0.5'] * 3 + vals[3:])}\n",
                           f"timestamp {float(stamp)} is given twice with different poses"),
                          (good.replace(rows[2], " ".join(rows[2].split()[:1] + ["nan"] + rows[2].split()[2:])),
                           "pose 3 (timestamp"),
                          (good.replace(rows[2], " ".join(rows[2].split()[:1] + ["1e30"] + rows[2].split()[2:])),
                           "has a translation beyond 1e5 m")):
        gt_path.write_text(text)
        with pytest.raises(DatasetError, match=re.escape(f"{gt_path}: ") + ".*" + re.escape(message)):
            import_tum(tmp_path / "tum", tmp_path / "o4")
    gt_path.write_text(good + rows[1] + "\n")  # the same line twice is harmless
    import_tum(tmp_path / "tum", tmp_path / "o5")
    gone = sorted((tmp_path / "tum" / "rgb").iterdir())[0]
    gone.unlink()  # an absent frame is normal: skipped and listed, as docs/usage.md says
    report = import_tum(tmp_path / "tum", tmp_path / "o3")
    assert report["frames"] == 5 and report["skipped"] == [f"rgb/{gone.name}: named in rgb.txt but not found"]
    depth = sorted((tmp_path / "tum" / "depth").iterdir())[1]
    depth.unlink()
    report = import_tum(tmp_path / "tum", tmp_path / "o6")
    assert report["frames"] == 4 and f"its depth depth/{depth.name} is named in depth.txt but not found" in report["skipped"][-1]
    big = sorted((tmp_path / "tum" / "depth").iterdir())[2]  # a depth map of another size than its colour image
    cv2.imwrite(str(big), np.zeros((30, 40), np.uint16))
    with pytest.raises(DatasetError, match=r"\.png: its depth map is 40x30, its camera 80x60: depth must be registered"):
        import_tum(tmp_path / "tum", tmp_path / "o7")


def _write_nerfstudio(scene, frames, d):
    (d / "images").mkdir(parents=True)
    intr = scene.intrinsics
    out = {"fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy, "w": intr.width, "h": intr.height,
           "frames": []}
    for k, f in enumerate(frames):
        shutil.copyfile(f.color_path, d / "images" / f"{k:04d}.png")
        gl = f.pose @ np.linalg.inv(OPENGL_TO_OPENCV)
        out["frames"].append({"file_path": f"images/{k:04d}.png", "transform_matrix": gl.tolist()})
    (d / "transforms.json").write_text(json.dumps(out))


def test_nerfstudio_round_trip_and_bad_inputs(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_nerfstudio(scene, frames, tmp_path / "ns")
    report = import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "mine", test_every=5)
    assert report["frames"] == len(frames)
    back = load_scene(tmp_path / "root", "mine")
    src = [f for k, f in enumerate(frames) if k % 5 != 4] + [f for k, f in enumerate(frames) if k % 5 == 4]
    for a, b in zip(src, back.train + back.test):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
    assert back.intrinsics == scene.intrinsics
    (tmp_path / "ns" / "images" / "0002.png").unlink()  # an absent frame is skipped and listed, not fatal
    report = import_nerfstudio(tmp_path / "ns", tmp_path / "root1" / "mine")
    assert report["frames"] == len(frames) - 1 and report["skipped"] == ["images/0002.png (frame 2): image not found"]
    good = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    tf = tmp_path / "ns" / "transforms.json"

    def bad(edit, message, name):
        doc = json.loads(json.dumps(good))
        edit(doc)
        tf.write_text(json.dumps(doc))
        with pytest.raises(DatasetError, match=re.escape(f"{tf}: {message}")):
            import_nerfstudio(tmp_path / "ns", tmp_path / name)

    bad(lambda d: d["frames"][1].pop("file_path"), "frame 1 has no file_path", "o1")
    bad(lambda d: d["frames"].__setitem__(1, "frame"), "frame 1 must be a JSON object, got str", "o2")
    bad(lambda d: d.__setitem__("frames", {"a": 1}), "expected a JSON object with a 'frames' list", "o3")
    bad(lambda d: d["frames"][0].__setitem__("transform_matrix", "eye(4)"), "frame 0 transform_matrix must be a finite 4x4", "o4")
    bad(lambda d: d["frames"][0].__setitem__("w", "eighty"), "frame 0: w must be a finite number, got 'eighty'", "o5")
    bad(lambda d: d.__setitem__("depth_unit_scale_factor", "0.001"), "depth_unit_scale_factor must be a finite number", "o6")

    def scaled(d):
        m = np.asarray(d["frames"][3]["transform_matrix"])
        m[:3, :3] *= 2
        d["frames"][3]["transform_matrix"] = m.tolist()

    bad(scaled, "frame 3 transform_matrix's rotation is not orthonormal (scale 2", "o7")

    def far(d):
        d["frames"][4]["transform_matrix"][0][3] = 1e30

    bad(far, "frame 4 translation", "o10")
    for name in [f["file_path"] for f in good["frames"]]:
        (tmp_path / "ns" / name).unlink(missing_ok=True)
    tf.write_text(json.dumps(good))
    with pytest.raises(DatasetError, match="no frame could be imported"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "o8")
    tf.write_text("{}")
    with pytest.raises(DatasetError, match=r"transforms.json: expected a JSON object with a 'frames' list"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "o9")


def _write_colmap(scene, frames, d, binary=False, every=7, model="PINHOLE"):
    """The generator's frames as a COLMAP model written by pycolmap: one 3D point per sampled pixel with depth,
    observed by its own image at that pixel (COLMAP pixel centres at +0.5)."""
    pycolmap = pytest.importorskip("pycolmap")
    (d / "images").mkdir(parents=True)
    (d / "sparse" / "0").mkdir(parents=True)
    i = scene.intrinsics
    params = [i.fx, i.fy, i.cx + 0.5, i.cy + 0.5] if model == "PINHOLE" else [i.fx, i.cx + 0.5, i.cy + 0.5, 0.01]
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model=model, width=i.width, height=i.height,
                                                    params=np.array(params)))
    k_inv = np.linalg.inv(i.K)
    observed = []
    for k, f in enumerate(frames):
        name = f"{k:04d}.png"
        shutil.copyfile(f.color_path, d / "images" / name)
        depth = load_depth(f.depth_path)
        vs, us = np.mgrid[0 : i.height : every, 0 : i.width : every]
        keep = depth[vs, us] > 0
        us, vs = us[keep], vs[keep]
        pts = [pycolmap.Point2D(np.array([u + 0.5, v + 0.5])) for u, v in zip(us, vs)]
        w2c = np.linalg.inv(f.pose)
        img = pycolmap.Image(name=name, points2D=pycolmap.Point2DList(pts), camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(w2c[:3, :4]))
        for j, (u, v) in enumerate(zip(us, vs)):
            x_cam = depth[v, u] * (k_inv @ [u, v, 1.0])
            xyz = f.pose[:3, :3] @ x_cam + f.pose[:3, 3]
            pid = rec.add_point3D(xyz, pycolmap.Track())
            rec.add_observation(pid, pycolmap.TrackElement(k + 1, j))
        observed.append((us, vs, depth[vs, us]))
    (rec.write_binary if binary else rec.write_text)(str(d / "sparse" / "0"))
    return observed


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_round_trip_with_sparse_depth(tiny_synthetic, tmp_path, binary):
    from distillpose_jax.data import mining
    from distillpose_jax.geometry import overlap_from_sampled_depth

    scene, frames = _frames(tiny_synthetic)
    observed = _write_colmap(scene, frames, tmp_path / "proj", binary)
    report = import_colmap(tmp_path / "proj" / "sparse" / "0", tmp_path / "root" / "mine", test_every=4)
    assert report["frames"] == len(frames) and not report["skipped"] and "inverted" in report["convention"]
    back = load_scene(tmp_path / "root", "mine")
    assert back.sparse_depth and back.intrinsics == scene.intrinsics
    src = [k for k in range(len(frames)) if k % 4 != 3] + [k for k in range(len(frames)) if k % 4 == 3]
    for k, b in zip(src, back.train + back.test):  # image-name order = capture order
        np.testing.assert_allclose(b.pose, frames[k].pose, atol=1e-6)
        us, vs, z = observed[k]
        d = load_depth(b.depth_path)
        np.testing.assert_allclose(d[vs, us], z, atol=1e-3)  # the observed points' depth, to the millimetre
        assert np.count_nonzero(d) == len(us)
    # Mining pools sparse cells: overlaps from the points agree with the dense depth they were sampled from.
    a, c = back.train[0], back.train[3]
    K = back.intrinsics.K
    sparse = mining.pool_sparse_depth(load_depth(a.depth_path), 8)
    dense = load_depth(frames[src[0]].depth_path)[::8, ::8]
    o_sparse = float(overlap_from_sampled_depth(sparse, a.pose, c.pose, K, back.intrinsics.image_size, 8))
    o_dense = float(overlap_from_sampled_depth(dense, a.pose, c.pose, K, back.intrinsics.image_size, 8))
    assert abs(o_sparse - o_dense) < 0.1, (o_sparse, o_dense)


def test_pool_sparse_depth_keeps_every_isolated_point():
    from distillpose_jax.data.mining import pool_sparse_depth

    d = np.zeros((20, 30), np.float32)
    d[3, 5], d[3, 6], d[17, 29] = 2.0, 1.5, 4.0  # two in one cell: the nearer is kept
    out = pool_sparse_depth(d, 8)
    assert out.shape == (3, 4) and out[0, 0] == 1.5 and out[2, 3] == 4.0 and np.count_nonzero(out) == 2


def test_colmap_bad_inputs(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_colmap(scene, frames[:4], tmp_path / "proj")
    model = tmp_path / "proj" / "sparse" / "0"
    with pytest.raises(DatasetError, match=r"nopts: points3D.bin/.txt not found \(a COLMAP sparse model\)$"):
        shutil.copytree(model, tmp_path / "nopts")
        (tmp_path / "nopts" / "points3D.txt").unlink()
        import_colmap(tmp_path / "nopts", tmp_path / "o1", images=tmp_path / "proj" / "images")
    with pytest.raises(DatasetError, match=r"--scale must be a positive number of metres per unit of the capture, got -1"):
        import_colmap(model, tmp_path / "o2", scale=-1)
    (tmp_path / "proj" / "images" / "0002.png").unlink()  # an absent image is skipped and listed, not fatal
    report = import_colmap(model, tmp_path / "o3")
    assert report["frames"] == 3 and report["skipped"] == [f"0002.png: not found in {tmp_path / 'proj' / 'images'}"]
    with pytest.raises(DatasetError, match=r"nowhere: image folder not found \(pass --images DIR\)$"):
        import_colmap(model, tmp_path / "o5", images=tmp_path / "nowhere")
    # images of another size than the model's cameras (an undistorted model read with the originals): one line
    import cv2

    big = tmp_path / "big"
    big.mkdir()
    for f in sorted((tmp_path / "proj" / "images").iterdir()):
        cv2.imwrite(str(big / f.name), cv2.resize(cv2.imread(str(f)), None, fx=2, fy=2))
    i = scene.intrinsics
    with pytest.raises(DatasetError) as e:
        import_colmap(model, tmp_path / "o6", images=big)
    assert str(e.value) == (f"{big / '0000.png'}: image is {2 * i.width}x{2 * i.height}, but its camera 1 in {model} is "
                            f"{i.width}x{i.height}: the model's images are elsewhere (--images DIR; an undistorted "
                            "model's are PROJECT/dense/images)")
    with pytest.raises(DatasetError, match=r"^--test-every 10 with 3 frames would make no query: give at most --test-every 3$"):
        import_colmap(model, tmp_path / "o7", test_every=10)
    # as COLMAP's undistorter writes it: dense/sparse beside dense/images is read with those images by default,
    # while the project's own images (here of another size) stay where they are
    dense = tmp_path / "proj" / "dense"
    shutil.copytree(model, dense / "sparse")
    shutil.copytree(tmp_path / "proj" / "images", dense / "images")
    shutil.rmtree(tmp_path / "proj" / "images")
    shutil.copytree(big, tmp_path / "proj" / "images")
    report = import_colmap(dense / "sparse", tmp_path / "o8")
    assert report["frames"] == 3 and f"images from {dense / 'images'};" in report["convention"]


@pytest.mark.parametrize("model, params", [("SIMPLE_RADIAL", [0.05]), ("RADIAL", [0.05, -0.01]),
                                           ("OPENCV", [0.05, -0.01, 0.001, -0.001]),
                                           ("FULL_OPENCV", [0.05, -0.01, 0.001, -0.001, 0.002, 0.0, 0.0, 0.0]),
                                           ("SIMPLE_RADIAL_FISHEYE", [0.03]), ("OPENCV_FISHEYE", [0.03, -0.01, 0.0, 0.0])])
def test_colmap_distorted_cameras_are_undistorted_by_opencv(tiny_synthetic, tmp_path, model, params):
    """COLMAP's distortion models are undistorted on import with OpenCV's maps, one per camera, said in the report:
    the colour image equals cv2's own remap of the source, and the pinhole camera is the new one."""
    import cv2

    from distillpose_jax.data.importers import COLMAP_DISTORTED, Undistorter

    scene, frames = _frames(tiny_synthetic)
    _write_colmap(scene, frames[:4], tmp_path / "proj", model="PINHOLE")
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(tmp_path / "proj" / "sparse" / "0"))
    i = scene.intrinsics
    single = model in ("SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE")
    base = [i.fx, i.cx + 0.5, i.cy + 0.5] if single else [i.fx, i.fy, i.cx + 0.5, i.cy + 0.5]
    cam = rec.cameras[1]
    rec.cameras[1] = pycolmap.Camera(camera_id=1, model=model, width=cam.width, height=cam.height, params=np.array(base + params))
    rec.write_text(str(tmp_path / "proj" / "sparse" / "0"))
    report = import_colmap(tmp_path / "proj" / "sparse" / "0", tmp_path / "root" / "u", test_every=4)
    assert f"camera 1 {model}" in report["convention"] and "removed by OpenCV" in report["convention"]
    fx, fy, cx, cy, ocv, coeffs = COLMAP_DISTORTED[model](base + params)
    und = Undistorter(ocv, np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]]), coeffs, (i.width, i.height))
    back = load_scene(tmp_path / "root", "u")
    assert back.intrinsics.fx == pytest.approx(und.K[0, 0]) and back.intrinsics.cx == pytest.approx(und.K[0, 2])
    src = cv2.imread(str(tmp_path / "proj" / "images" / "0000.png"))
    got = cv2.imread(back.train[0].color_path)
    np.testing.assert_array_equal(got, und(src))


def test_colmap_cameras_and_poses_that_cannot_be_right_are_refused(tiny_synthetic, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    scene, frames = _frames(tiny_synthetic)
    _write_colmap(scene, frames[:3], tmp_path / "proj")
    model = tmp_path / "proj" / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    i = scene.intrinsics
    for params, kind, message in (([0.0, i.fy, i.cx, i.cy], "PINHOLE", "camera 1 (PINHOLE) has fx=0 "),
                                  ([i.fx, i.cx, i.cy, 1e6], "SIMPLE_RADIAL", "camera 1 (SIMPLE_RADIAL) has distortion k1=1e+06, beyond |1|")):
        rec.cameras[1] = pycolmap.Camera(camera_id=1, model=kind, width=i.width, height=i.height, params=np.array(params))
        rec.write_text(str(model))
        with pytest.raises(DatasetError) as e:
            import_colmap(model, tmp_path / f"o-{kind}")
        assert str(e.value).startswith(f"{model}: {message}")
    _write_colmap(scene, frames[:3], tmp_path / "proj2")
    text = tmp_path / "proj2" / "sparse" / "0" / "images.txt"
    lines = text.read_text().splitlines()
    first = next(k for k, ln in enumerate(lines) if ln.strip() and not ln.startswith("#"))
    parts = lines[first].split()
    lines[first] = " ".join(parts[:1] + ["0", "0", "0", "0"] + parts[5:])
    text.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=rf"images\.txt: image {re.escape(parts[9])} has quaternion 0 0 0 0, which is no "
                                           r"rotation$"):
        import_colmap(text.parent, tmp_path / "o-q")


def test_tum_folder_without_rgb_txt_is_listed_by_its_file_names(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    (tmp_path / "tum" / "rgb.txt").unlink()
    (tmp_path / "tum" / "depth.txt").unlink()
    report = import_tum(tmp_path / "tum", tmp_path / "root" / "listed", test_every=3)
    assert report["frames"] == 6  # rgb/ and depth/ listed by their timestamped names
    back = load_scene(tmp_path / "root", "listed")
    assert all(f.depth_path is not None for f in back.train + back.test)
    for a, b in zip([f for k, f in enumerate(frames[:6]) if k % 3 != 2], back.train):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)


def test_tum_without_depth_imports_as_a_depth_free_scene(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    (tmp_path / "tum" / "depth.txt").unlink()
    shutil.rmtree(tmp_path / "tum" / "depth")  # (a depth/ folder without its list would be listed by its names)
    report = import_tum(tmp_path / "tum", tmp_path / "root" / "rgbonly", test_every=3)
    assert report["frames"] == 6 and "no depth.txt: a depth-free scene" in report["convention"]
    back = load_scene(tmp_path / "root", "rgbonly")
    assert all(f.depth_path is None for f in back.train + back.test)
    for a, b in zip([f for k, f in enumerate(frames[:6]) if k % 3 != 2], back.train):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)


@pytest.mark.parametrize("model,coeffs", [("OPENCV", {"k1": -0.12, "k2": 0.03, "p1": 0.001, "p2": -0.002}),
                                          ("OPENCV_FISHEYE", {"k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": 0.0})])
def test_nerfstudio_distortion_is_removed_and_scale_applied(tiny_synthetic, tmp_path, model, coeffs):
    """A distorted camera: every image is undistorted by OpenCV's maps into the new pinhole intrinsics (equal to
    cv2.undistort / cv2.fisheye.undistortImage of the source), said in the report; --scale multiplies translations."""
    scene, frames = _frames(tiny_synthetic)
    _write_nerfstudio(scene, frames[:5], tmp_path / "ns")
    tf = tmp_path / "ns" / "transforms.json"
    doc = json.loads(tf.read_text())
    doc.update(camera_model=model, **coeffs)
    tf.write_text(json.dumps(doc))
    report = import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "d", test_every=3, scale=2.0)
    assert f"{model} distortion" in report["convention"] and "removed by OpenCV" in report["convention"]
    back = load_scene(tmp_path / "root", "d")
    i = scene.intrinsics
    K = i.K
    if model == "OPENCV":
        d = np.array([coeffs["k1"], coeffs["k2"], coeffs["p1"], coeffs["p2"], 0.0])
        new_k = cv2.getOptimalNewCameraMatrix(K, d, (i.width, i.height), 0.0)[0]
        want = cv2.undistort(cv2.imread(str(tmp_path / "ns" / "images" / "0000.png")), K, d, None, new_k)
    else:
        d = np.array([coeffs[k] for k in ("k1", "k2", "k3", "k4")])
        new_k = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, d, (i.width, i.height), np.eye(3), balance=0.0)
        want = cv2.fisheye.undistortImage(cv2.imread(str(tmp_path / "ns" / "images" / "0000.png")), K, d, Knew=new_k)
    np.testing.assert_allclose(back.intrinsics.K, new_k, rtol=1e-6)
    got = cv2.imread(back.train[0].color_path)
    assert got.shape == want.shape and np.mean(np.abs(got.astype(int) - want.astype(int))) < 2.0
    np.testing.assert_allclose(back.train[0].pose[:3, 3], 2.0 * frames[0].pose[:3, 3], atol=1e-6)
    np.testing.assert_allclose(back.train[0].pose[:3, :3], frames[0].pose[:3, :3], atol=1e-6)
    doc.update(camera_model="EQUIRECTANGULAR")
    tf.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match="camera_model 'EQUIRECTANGULAR' is not one of OPENCV, OPENCV_FISHEYE"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "e")


def _crop(img, k):
    """Frame k's own camera: a crop whose corner moves with k (another principal point and size per image)."""
    x0, y0 = 2 * (k % 3), k % 2
    return img[y0:, x0:], x0, y0


def test_nerfstudio_per_frame_cameras_jpeg_and_camera_angle_only(tiny_synthetic, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    frames = frames[:9]
    intr = scene.intrinsics
    src = tmp_path / "ns"
    (src / "images").mkdir(parents=True)
    doc = {"fl_x": intr.fx, "fl_y": intr.fy, "frames": []}
    want = []
    for k, f in enumerate(frames):
        img, x0, y0 = _crop(cv2.imread(str(f.color_path)), k)
        cv2.imwrite(str(src / "images" / f"{k:04d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        h, w = img.shape[:2]
        gl = f.pose @ np.linalg.inv(OPENGL_TO_OPENCV)
        doc["frames"].append({"file_path": f"images/{k:04d}.jpg", "transform_matrix": gl.tolist(),
                              "cx": intr.cx - x0, "cy": intr.cy - y0, "w": w, "h": h})
        want.append((intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, w, h))
    (src / "transforms.json").write_text(json.dumps(doc))
    report = import_nerfstudio(src, tmp_path / "root" / "crops", test_every=3)
    assert report["cameras"] == 6 and "frames carry their own (frame-XXXXXX.intrinsics.json)" in report["convention"]
    back = load_scene(tmp_path / "root", "crops")
    order = [k for k in range(9) if k % 3 != 2] + [k for k in range(9) if k % 3 == 2]
    for k, b in zip(order, back.train + back.test):
        got = back.frame_intrinsics(b)
        assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == pytest.approx(want[k])
        # JPEG stays JPEG, byte for byte, and reads back at its own size
        assert b.color_path.endswith(".color.jpg") and b.name.endswith(".color.jpg")
        assert open(b.color_path, "rb").read() == (src / "images" / f"{k:04d}.jpg").read_bytes()
        assert cv2.imread(b.color_path).shape[:2] == (want[k][5], want[k][4])
    # instant-ngp: camera_angle_x only, no cx/cy (the centre) and no w/h (the image's own size)
    ngp = tmp_path / "ngp"
    shutil.copytree(src / "images", ngp / "images")
    angle = 1.1
    frames_doc = [{"file_path": fr["file_path"], "transform_matrix": fr["transform_matrix"]} for fr in doc["frames"]]
    (ngp / "transforms.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames_doc}))
    import_nerfstudio(ngp, tmp_path / "root2" / "ngp", test_every=3)
    back = load_scene(tmp_path / "root2", "ngp")
    for b in back.train + back.test:
        got = back.frame_intrinsics(b)
        assert got.fx == pytest.approx(0.5 * got.width / np.tan(angle / 2)) and got.fy == got.fx
        assert (got.cx, got.cy) == (got.width / 2, got.height / 2)
    (ngp / "transforms.json").write_text(json.dumps({"camera_angle_x": 4.0, "frames": frames_doc}))
    with pytest.raises(DatasetError, match=re.escape("frame 0: camera_angle_x must be in (0, pi) radians, got 4.0")):
        import_nerfstudio(ngp, tmp_path / "o1")
    (ngp / "transforms.json").write_text(json.dumps({"frames": frames_doc}))
    with pytest.raises(DatasetError, match=re.escape("frame 0 lacks fl_x (or camera_angle_x), per frame or global")):
        import_nerfstudio(ngp, tmp_path / "o2")


def test_colmap_one_camera_per_image(tiny_synthetic, tmp_path):
    """COLMAP's default (one camera per image, as image_undistorter's output has): every image keeps its own
    camera; the most common one is the scene's."""
    pycolmap = pytest.importorskip("pycolmap")
    scene, frames = _frames(tiny_synthetic)
    frames = frames[:6]
    d = tmp_path / "proj"
    (d / "images").mkdir(parents=True)
    (d / "sparse" / "0").mkdir(parents=True)
    i = scene.intrinsics
    rec = pycolmap.Reconstruction()
    want = {}
    for k, f in enumerate(frames):
        img, x0, y0 = _crop(cv2.imread(str(f.color_path)), k)
        name = f"{k:04d}.png"
        cv2.imwrite(str(d / "images" / name), img)
        h, w = img.shape[:2]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=k + 1, model="PINHOLE", width=w, height=h,
                                                        params=np.array([i.fx, i.fy, i.cx - x0 + 0.5, i.cy - y0 + 0.5])))
        w2c = np.linalg.inv(f.pose)
        im = pycolmap.Image(name=name, points2D=pycolmap.Point2DList([]), camera_id=k + 1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(w2c[:3, :4]))
        want[name] = (i.fx, i.fy, i.cx - x0, i.cy - y0, w, h)
    rec.write_text(str(d / "sparse" / "0"))
    report = import_colmap(d / "sparse" / "0", tmp_path / "root" / "cams", test_every=3)
    assert report["frames"] == 6 and report["cameras"] == 6
    back = load_scene(tmp_path / "root", "cams")
    names = sorted(want)
    order = [k for k in range(6) if k % 3 != 2] + [k for k in range(6) if k % 3 == 2]
    for k, b in zip(order, back.train + back.test):
        got = back.frame_intrinsics(b)
        assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == pytest.approx(want[names[k]])
        assert load_depth(b.depth_path).shape == (got.height, got.width)  # sparse depth on the image's own camera


def test_import_scene_is_all_or_nothing(tiny_synthetic, tmp_path, monkeypatch):
    """A bad --intrinsics, a full disk in the middle, an --out that is a file: nothing is left behind (no half
    scene that loads with the default camera), and the same command then works."""
    import errno

    from distillpose_jax import config
    from distillpose_jax.cli import import_scene
    from distillpose_jax.data.importers import scene as scene_writer

    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    out = tmp_path / "root" / "mine"
    with pytest.raises(config.ConfigError) as e:
        import_scene.main(["--from", "tum", str(tmp_path / "tum"), "--out", str(out), "--intrinsics", "nan,525,320,240"])
    assert str(e.value) == "--intrinsics: fx and fy must be positive and every value finite, got 'nan,525,320,240'"
    with pytest.raises(config.ConfigError) as e:  # each format's own options: another format's is refused
        import_scene.main(["--from", "tum", str(tmp_path / "tum"), "--out", str(out), "--images", "elsewhere"])
    assert str(e.value) == "--images is an option of --from colmap; --from tum does not use it"
    assert not out.exists()
    real_write, calls = scene_writer.write_frame, []

    def full_disk(*a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(a[0]))
        return real_write(*a, **kw)

    monkeypatch.setattr(scene_writer, "write_frame", full_disk)
    with pytest.raises(OSError):
        import_scene.main(["--from", "tum", str(tmp_path / "tum"), "--out", str(out), "--test-every", "3"])
    assert not out.exists() and list((tmp_path / "root").iterdir()) == []
    monkeypatch.undo()
    import_scene.main(["--from", "tum", str(tmp_path / "tum"), "--out", str(out), "--test-every", "3"])
    assert load_scene(tmp_path / "root", "mine").intrinsics.fx == 525.0 * 80 / 640 and len(list((tmp_path / "root").iterdir())) == 1
    (tmp_path / "afile").write_text("x")
    with pytest.raises(config.ConfigError, match="afile: --out names a folder to write into, and this is a file"):
        import_scene.main(["--from", "tum", str(tmp_path / "tum"), "--out", str(tmp_path / "afile")])


def test_text_files_that_are_not_utf8_are_one_line(tiny_synthetic, tmp_path):
    """rgb.txt, transforms.json and a split file with bytes that are not UTF-8: one DatasetError naming the file
    and the line, never a UnicodeDecodeError traceback."""
    import json as json_

    from distillpose_jax.data.sevenscenes import read_split

    scene, frames = _frames(tiny_synthetic)
    _write_tum(scene, frames[:6], tmp_path / "tum")
    with open(tmp_path / "tum" / "rgb.txt", "ab") as f:
        f.write(b"1.0 rgb/caf\xe9.png\n")
    lines = (tmp_path / "tum" / "rgb.txt").read_bytes().count(b"\n")
    with pytest.raises(DatasetError) as e:
        import_tum(tmp_path / "tum", tmp_path / "o1")
    assert str(e.value) == f"{tmp_path / 'tum' / 'rgb.txt'}:{lines}: not UTF-8 text (byte 0xe9); save it as UTF-8"
    (tmp_path / "ns").mkdir()
    (tmp_path / "ns" / "transforms.json").write_bytes(json_.dumps({"frames": []}).encode()[:-1] + b', "x": "\xff"}')
    with pytest.raises(DatasetError, match=r"transforms.json:1: not UTF-8 text \(byte 0xff\); save it as UTF-8$"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "o2")
    (tmp_path / "TrainSplit.txt").write_bytes(b"sequence1\n\x80sequence2\n")
    with pytest.raises(DatasetError, match=r"TrainSplit.txt:2: not UTF-8 text \(byte 0x80\); save it as UTF-8$"):
        read_split(tmp_path / "TrainSplit.txt")


@pytest.mark.parametrize("scale", [0.0, -2.0, float("nan"), float("inf")])
def test_a_scale_that_is_not_a_positive_number_is_refused_by_every_importer(scale):
    from distillpose_jax.data.importers.scene import checked_scale

    with pytest.raises(DatasetError, match=r"^--scale must be a positive number of metres per unit of the capture, got "):
        checked_scale(scale)
    assert checked_scale(None) == (1.0, False) and checked_scale(0.5) == (0.5, True)


def test_an_import_records_its_sources_and_its_lens_and_says_what_comes_next(tiny_synthetic, tmp_path, capsys):
    """``sources.json`` names each frame's file in the capture; a distorted camera is recorded as ``"capture"`` (the
    lens before undistortion) and read back as the scene's ``capture_camera``; the import's ``next:`` line is the
    geometric database for any capture, and training only where the capture has the frames for it."""
    from distillpose_jax.cli import import_scene

    scene, frames = _frames(tiny_synthetic)
    _write_nerfstudio(scene, frames[:6], tmp_path / "ns")
    tf = tmp_path / "ns" / "transforms.json"
    doc = json.loads(tf.read_text())
    doc.update(camera_model="OPENCV", k1=-0.05)
    tf.write_text(json.dumps(doc))
    out = tmp_path / "root" / "lens"
    import_scene.main(["--from", "nerfstudio", str(tmp_path / "ns"), "--out", str(out), "--test-every", "3"])
    said = capsys.readouterr().out.splitlines()
    back = load_scene(tmp_path / "root", "lens")
    assert back.sources == {"/seq-01/frame-000000.color.png": "images/0000.png", "/seq-01/frame-000001.color.png": "images/0001.png",
                            "/seq-02/frame-000000.color.png": "images/0002.png", "/seq-01/frame-000002.color.png": "images/0003.png",
                            "/seq-01/frame-000003.color.png": "images/0004.png", "/seq-02/frame-000001.color.png": "images/0005.png"}
    assert back.capture_camera.model == "OPENCV" and dict(back.capture_camera.coeffs) == {"k1": -0.05}
    assert back.capture_camera.pinhole == back.intrinsics
    assert said[-2] == (f"next: bin/build-db --data {out.parent} --scene lens --out lens.db.npz && bin/localize --db "
                        "lens.db.npz PHOTO.jpg (no training: PnP on the capture's points)")
    assert said[-1] == ("note: 4 training frames are too few to train the paper's network (it needs at least 20); the "
                        "geometric database above needs none")
    doc.update(k1=1e6)
    tf.write_text(json.dumps(doc))
    with pytest.raises(DatasetError, match=r"transforms.json: frame 0: OPENCV camera: distortion k1=1e\+06 is not a lens"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "bad")


def test_importers_refuse_what_cannot_be_right(tiny_synthetic, tmp_path):
    """One image listed twice with two poses; a depth unit that wraps uint16 millimetres, or none at all; a camera
    of another size than its images: each one line naming the file, before anything is written."""
    scene, frames = _frames(tiny_synthetic)
    _write_nerfstudio(scene, frames[:5], tmp_path / "ns")
    tf = tmp_path / "ns" / "transforms.json"
    good = json.loads(tf.read_text())
    twice = json.loads(json.dumps(good))
    twice["frames"].append(dict(twice["frames"][1], transform_matrix=twice["frames"][2]["transform_matrix"]))
    tf.write_text(json.dumps(twice))
    with pytest.raises(DatasetError, match=r"0001\.png: listed twice in .*transforms\.json with two poses \(.* apart\): an "
                                           r"image has one pose; remove one of the entries$"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "a")
    same = json.loads(json.dumps(good))
    same["frames"].append(dict(same["frames"][1]))
    tf.write_text(json.dumps(same))
    report = import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "b", test_every=2)
    assert report["frames"] == 5 and report["skipped"][-1].endswith("0001.png: listed twice with the same pose (kept once)")
    for factor in (-1e-3, 0, 1.0):
        tf.write_text(json.dumps(dict(good, depth_unit_scale_factor=factor)))
        with pytest.raises(DatasetError, match=rf"transforms\.json: depth_unit_scale_factor must be metres per depth unit in "
                                               rf"\[1e-06, 0\.1\] \(nerfstudio's default 0\.001: millimetres\), got {factor:g}$"):
            import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "c")
    tf.write_text(json.dumps(dict(good, w=good["w"] * 2, h=good["h"] * 2)))
    with pytest.raises(DatasetError, match=r"0000\.png: image is 80x60, but its camera in .*transforms\.json is 160x120: a "
                                           r"camera is calibrated at one size"):
        import_nerfstudio(tmp_path / "ns", tmp_path / "root" / "d")
    assert sorted(p.name for p in (tmp_path / "root").iterdir()) == ["b"]
