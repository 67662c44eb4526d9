import numpy as np
import pytest

pytest.importorskip("jax2onnx", reason="ONNX export needs jax2onnx (in the test extra)")
pytest.importorskip("onnxruntime", reason="ONNX verification needs onnxruntime (in the test extra)")


def test_export_round_trip_random_and_real_images(finetuned, tmp_path, sample_root):
    import cv2

    from distillpose_jax import build_database, load_model, localize
    from distillpose_jax.data import load_color, load_scene
    from distillpose_jax.export import export
    from distillpose_jax.onnx_localize import OnnxLocalizer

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
