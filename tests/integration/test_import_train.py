"""An imported capture trains like any scene in the 7-Scenes layout (TUM, nerfstudio, COLMAP; tiny sizes)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from distillpose_jax.config import apply_overrides
from distillpose_jax.data.importers import import_colmap, import_nerfstudio, import_tum
from distillpose_jax.train import run_finetune, run_pretrain

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from test_importers import _frames, _write_colmap, _write_nerfstudio, _write_tum  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("fmt", ["tum", "nerfstudio", "colmap"])
def test_imported_scene_pretrains_and_finetunes(fmt, tiny_synthetic, tiny_cfg, tmp_path):
    scene, frames = _frames(tiny_synthetic)
    if fmt == "tum":
        _write_tum(scene, frames, tmp_path / "src")
        i = scene.intrinsics
        import_tum(tmp_path / "src", tmp_path / "root" / "mine", test_every=4, intrinsics=(i.fx, i.fy, i.cx, i.cy))
    elif fmt == "colmap":
        _write_colmap(scene, frames, tmp_path / "src", binary=True)
        import_colmap(tmp_path / "src" / "sparse" / "0", tmp_path / "root" / "mine", test_every=4)
    else:
        _write_nerfstudio(scene, frames, tmp_path / "src")
        import_nerfstudio(tmp_path / "src", tmp_path / "root" / "mine", test_every=4)
    cfg = apply_overrides(tiny_cfg, [f"data.root={tmp_path / 'root'}", "pretrain.steps=4", "finetune.steps=2",
                                     "nnnet.candidates=20", "camnet.candidates=20"])
    assert run_pretrain(cfg, tmp_path / "pre", progress=False)["step"] == 4
    import json  # the workdir knows its poses' unit, which its validation lines print (a capture of unknown scale: 'units')
    assert json.loads((tmp_path / "pre" / "run.json").read_text())["units"] == ("m" if fmt == "tum" else "units")
    if fmt != "nerfstudio":  # nerfstudio carries no depth here; COLMAP's sparse depth gives CamNet its overlaps
        ft = run_finetune(apply_overrides(cfg, ["aux.name=PA"]), tmp_path / "ft", tmp_path / "pre", progress=False)
        assert ft["step"] == 2
    # and evaluates like any scene: the rows of the tables, finite medians
    from distillpose_jax.data.resolve import load_scenes
    from distillpose_jax.eval.evaluate import evaluate_model
    from distillpose_jax.inference import load_model

    _, scenes = load_scenes(cfg.data, verbose=False)
    wd = tmp_path / ("ft" if fmt != "nerfstudio" else "pre")
    avg = evaluate_model(load_model(wd, None if fmt != "nerfstudio" else 1), scenes, progress=False).average()
    assert avg["queries"] == len(frames) // 4 and np.isfinite(avg["regression"]["t_median_m"])
