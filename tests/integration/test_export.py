"""ONNX export and the ONNX Runtime backends give the JAX answers (trained tiny models)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from distillpose_jax import build_database, load_model, localize
from distillpose_jax.workdir import read_run
from distillpose_jax.data import load_color, load_scene
from distillpose_jax.data.resolve import load_scenes
from distillpose_jax.inference import LocalizeError

pytest.importorskip("jax2onnx", reason="ONNX export needs jax2onnx (in the test extra)")
pytest.importorskip("onnxruntime", reason="ONNX verification needs onnxruntime (in the test extra)")
pytestmark = pytest.mark.slow


def test_export_round_trip_random_and_real_images(finetuned, tmp_path, sample_root):
    from distillpose_jax.deploy import onnx_localize
    from distillpose_jax.deploy.export import export
    from distillpose_jax.deploy.onnx_localize import OnnxLocalizer

    model = load_model(finetuned)
    real = load_scene(sample_root, "redkitchen").train[:3]
    imgs = np.stack([cv2.resize(load_color(f.color_path), (model.image_size,) * 2, interpolation=cv2.INTER_AREA)
                     for f in real])
    meta = export(model, tmp_path / "onnx", imgs)
    assert meta["checked_images"] == 7 and all(e <= 1e-4 for e in meta["max_abs_diff"].values())
    # The numpy + onnxruntime localizer gives the JAX answer.
    db = build_database(model, real, progress=False, batch_size=4)
    db.save(tmp_path / "db.npz")
    loc = OnnxLocalizer(tmp_path / "onnx", tmp_path / "db.npz")
    query = load_color(load_scene(sample_root, "redkitchen").test[0].color_path)
    t, q, name = loc(query)
    ref = localize(query, db)
    assert name == ref.name
    np.testing.assert_allclose(t, ref.t, atol=1e-4)
    np.testing.assert_allclose(np.abs(q @ ref.q), 1.0, atol=1e-5)
    # As a script: a bad image is one line and the others still localize; a database of another model is refused.
    script = [sys.executable, str(Path(onnx_localize.__file__))]
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(query, cv2.COLOR_RGB2BGR))
    (tmp_path / "bad.png").write_bytes(b"not a png")
    r = subprocess.run([*script, str(tmp_path / "onnx"), str(tmp_path / "db.npz"), str(tmp_path / "bad.png"),
                        str(tmp_path / "q.png")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert [x for x in r.stderr.splitlines() if x.startswith("error: ")] == [f"error: {tmp_path / 'bad.png'}: not a readable colour image"]
    assert r.stdout.startswith(f"{tmp_path / 'q.png'}: t = ") and f"(neighbour {ref.name})" in r.stdout
    other = dataclasses.replace(db, fingerprint="0" * 16)
    other.save(tmp_path / "other.npz")
    r = subprocess.run([*script, str(tmp_path / "onnx"), str(tmp_path / "other.npz"), str(tmp_path / "q.png")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == "", r.stderr
    assert r.stderr.startswith(f"error: {tmp_path / 'onnx'}, {tmp_path / 'other.npz'}: {tmp_path / 'other.npz'} was built "
                               "by model 0000000000000000, the export is ")

    # --refine pnp without JAX (the library's geometric path on OpenCV and numpy): the same pose and inliers as
    # localize(..., refine="pnp"); a database without geometry is refused in one line
    scene = load_scene(sample_root, "redkitchen")
    db_geo = build_database(model, scene.train, progress=False, batch_size=4, geometry=scene)
    db_geo.save(tmp_path / "geo.npz")
    query = load_color(scene.test[4].color_path)  # a test frame PnP solves (the first has 9 inliers, the fifth 425)
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(query, cv2.COLOR_RGB2BGR))
    ref = localize(query, db_geo, refine="pnp")
    assert ref.inliers >= 30
    no_jax = ("import runpy, sys\n"
              "for m in ('jax', 'jaxlib', 'flax', 'optax', 'orbax'): sys.modules[m] = None\n"
              "sys.argv = sys.argv[1:]\nrunpy.run_path(sys.argv[0], run_name='__main__')")
    r = subprocess.run([sys.executable, "-c", no_jax, script[1], "--refine", "pnp", str(tmp_path / "onnx"),
                        str(tmp_path / "geo.npz"), str(tmp_path / "q.png")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith(f", PnP inliers {int(ref.inliers)})"), r.stdout
    t_line = r.stdout.split("t = ")[1].split(" q = ")[0]
    np.testing.assert_allclose(np.array(eval(t_line)), ref.t, atol=2e-4)  # printed to 4 decimals
    r = subprocess.run([sys.executable, "-c", no_jax, script[1], "--refine", "pnp", str(tmp_path / "onnx"),
                        str(tmp_path / "db.npz"), str(tmp_path / "q.png")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stdout == "" and r.stderr == (
        f"error: {tmp_path / 'onnx'}, {tmp_path / 'db.npz'}: {tmp_path / 'db.npz'}: --refine pnp needs a database built "
        "with bin/build-db --geometry\n"), r.stderr


def _scene_and_queries(workdir):
    _, cfg = read_run(workdir)
    scene = load_scenes(cfg.data)[1]["synth00"]
    return scene, np.stack([load_color(f.color_path) for f in scene.test[:4]])


def test_onnx_backend_of_localize_matches_jax(finetuned, tmp_path, monkeypatch):
    scene, q = _scene_and_queries(finetuned)
    monkeypatch.setenv("DISTILLPOSE_CACHE", str(tmp_path))  # export the encoder afresh
    model = load_model(finetuned)
    db = build_database(model, scene.train, progress=False, batch_size=8)
    ref, got = localize(q, db), localize(q, db, backend="onnx")
    np.testing.assert_array_equal(got.index, ref.index)
    np.testing.assert_allclose(got.t, ref.t, atol=1e-4)
    np.testing.assert_allclose(got.q, ref.q, atol=1e-4)


def test_onnx_backend_of_nnnet_matches_jax(pretrained, tmp_path, monkeypatch):
    """The NN-Net baseline's ORT path (layer-4 encoder exported) gives the JAX answer: the benchmark compares both."""
    scene, q = _scene_and_queries(pretrained)
    monkeypatch.setenv("DISTILLPOSE_CACHE", str(tmp_path))
    model = load_model(pretrained, layer=4)
    db = build_database(model, scene.train, progress=False, batch_size=8)
    ref, got = localize(q, db, method="nnnet"), localize(q, db, method="nnnet", backend="onnx")
    np.testing.assert_array_equal(got.index, ref.index)
    # Triangulating near-parallel rays amplifies the ~1e-6 descriptor differences (seen: 1e-4 on a 9.9 m centre).
    np.testing.assert_allclose(got.t, ref.t, atol=1e-3)
    np.testing.assert_allclose(np.abs(np.sum(got.q * ref.q, -1)), 1.0, atol=1e-5)


def test_int8_export_calibrates_on_the_scene_and_serves_both_paths(finetuned, tmp_path):
    """bin/export --int8 writes a finite int8 encoder close to float32; an int8 database and onnx_localize --int8."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from distillpose_jax.deploy.onnx_localize import OnnxLocalizer

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "onnx"
    r = subprocess.run([sys.executable, str(root / "bin" / "export"), "--workdir", str(finetuned), "--out", str(out),
                        "--int8", "--calibration", "16"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "encoder.int8.onnx: calibrated on 16 database images" in r.stdout
    info = json.loads((out / "model.json").read_text())["int8"]
    assert info["calibration_images"] == 16 and info["descriptor_rel_err_median"] < 0.1
    scene, queries = _scene_and_queries(finetuned)
    model = load_model(finetuned)
    db8 = build_database(model, scene.train, progress=False, encoder=str(out / "encoder.int8.onnx"))
    db32 = build_database(model, scene.train, progress=False, encoder="onnx")
    ref = build_database(model, scene.train, progress=False)
    np.testing.assert_allclose(db32.descriptors, ref.descriptors, atol=1e-4)  # ONNX Runtime float32 = JAX
    assert np.isfinite(db8.descriptors).all()
    rel = np.linalg.norm(db8.descriptors - ref.descriptors, axis=1) / np.linalg.norm(ref.descriptors, axis=1)
    assert np.median(rel) < 0.1
    db8.save(tmp_path / "db8.npz")
    t, q, name = OnnxLocalizer(out, tmp_path / "db8.npz", "encoder.int8.onnx")(queries[0])
    assert np.isfinite(t).all() and abs(np.linalg.norm(q) - 1) < 1e-5 and name in db8.names
    # localize with an exported encoder file as its backend: the int8 answer of the numpy deployment script,
    # and the float32 file's answer equals backend 'onnx'
    p8 = localize(queries[0], db8, backend=str(out / "encoder.int8.onnx"))
    assert p8.name == name
    np.testing.assert_allclose(p8.t, t, atol=1e-4)
    f32, ort = localize(queries, db32, backend=str(out / "encoder.onnx")), localize(queries, db32, backend="onnx")
    np.testing.assert_array_equal(f32.index, ort.index)
    np.testing.assert_allclose(f32.t, ort.t, atol=1e-5)
    with pytest.raises(Exception, match="encoder file not found"):
        build_database(model, scene.train, progress=False, encoder=str(tmp_path / "nope.onnx"))
    # provenance: the files record their model; another model's encoder is refused; a re-export without --int8
    # removes the previous model's int8 encoder
    from distillpose_jax.inference.model import random_model
    from distillpose_jax.deploy.onnx import onnx_fingerprint

    assert onnx_fingerprint(out / "encoder.int8.onnx") == onnx_fingerprint(out / "head.onnx") == model.fingerprint
    other = random_model("distilled", model.image_size, seed=7)
    with pytest.raises(LocalizeError, match=f"exported from model {model.fingerprint}, but the model in use is "
                                            f"{other.fingerprint}; export it again with bin/export"):
        build_database(other, scene.train[:4], progress=False, encoder=str(out / "encoder.int8.onnx"))
    r = subprocess.run([sys.executable, str(root / "bin" / "export"), "--workdir", str(finetuned), "--out", str(out)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "removed" in r.stderr and not (out / "encoder.int8.onnx").exists()


def test_bin_export_is_all_or_nothing(finetuned, tmp_path, monkeypatch):
    """bin/export builds the whole export beside --out and swaps it in: an export that fails half-way (here after
    the encoder is written) leaves the previous export byte for byte, and nothing else beside it."""
    from distillpose_jax.cli import export as export_cli

    out = tmp_path / "onnx"
    export_cli.main(["--workdir", str(finetuned), "--out", str(out)])
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"encoder.onnx", "head.onnx", "model.json", ".distillpose-output"}
    real_export = export_cli.export

    def dies_after_the_encoder(model, folder, check_images=None):
        real_export(model, folder, check_images)
        (folder / "head.onnx").unlink()
        raise RuntimeError("killed between the files")

    monkeypatch.setattr(export_cli, "export", dies_after_the_encoder)
    with pytest.raises(RuntimeError, match="killed between the files"):
        export_cli.main(["--workdir", str(finetuned), "--out", str(out)])
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["onnx"]
    # the head given where an encoder is wanted: one line, not an ONNX Runtime traceback
    # never over the workdir, inside it, or over a folder of the user's: refused before any work, nothing touched
    from distillpose_jax.config import ConfigError

    workdir_files = sorted(p.name for p in Path(finetuned).iterdir())
    for bad, message in ((finetuned, "the output folder would be the input"),
                         (Path(finetuned) / "onnx", "the output folder would lie inside the input")):
        with pytest.raises(ConfigError, match=message):
            export_cli.main(["--workdir", str(finetuned), "--out", str(bad)])
    assert sorted(p.name for p in Path(finetuned).iterdir()) == workdir_files
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("x")
    with pytest.raises(ConfigError, match=r"mine: exists and holds files bin/export did not write"):
        export_cli.main(["--workdir", str(finetuned), "--out", str(tmp_path / "mine")])
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "x"
    from distillpose_jax.deploy.onnx import onnx_file_encoder

    with pytest.raises(LocalizeError, match=r"head.onnx: not an encoder \(one image input \(B, S, S, 3\)\); its inputs are f_db"):
        onnx_file_encoder(out / "head.onnx", load_model(finetuned).fingerprint)
