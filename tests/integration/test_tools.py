"""The research tools whose figures docs/results.md reports (``tools/geometry_eval.py``, ``tools/in_sample_gap.py``):
each runs on real or tiny data and writes what its docstring says."""

import json

import numpy as np
import pytest

from distillpose_jax.infra.errors import LocalizeError
from tools import geometry_eval, in_sample_gap


def test_geometry_eval_on_the_real_sample(sample_root, tmp_path, capsys):
    out = tmp_path / "g.json"
    geometry_eval.main(["--data", str(sample_root), "--json", str(out)])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    # 14 database frames all looking one way: no camera-to-subject distance, said so rather than a crash
    assert "redkitchen (database depth, bow retrieval): PnP " in line and "distance unknown" in line
    (r,) = json.loads(out.read_text())
    assert (r["database_frames"], r["queries"], r["points"]) == (14, 6, "database depth")
    assert r["settings"]["candidates"] == 3 and r["settings"]["retrieval"] == "bow"
    assert r["pnp"]["t_median"] < r["thumbnail"]["t_median"]  # geometry beats its own fallback on real frames
    assert 0 < r["pnp_used"] <= 1 and set(r["usable_frame_recall"]) == {"bow", "thumbnail"}
    assert [d["ransac_seed"] for d in r["draws"]] == [None] and r["draws"][0]["pnp"] == r["pnp"]
    geometry_eval.main(["--data", str(sample_root), "--ransac-draws", "3,5", "--json", str(out)])
    (d,) = json.loads(out.read_text())
    assert [x["ransac_seed"] for x in d["draws"]] == [None, 3, 5] and d["pnp"] == r["pnp"]  # the first: as before
    assert "by RANSAC draw (the matches' order, then 3, 5): " in capsys.readouterr().out
    with pytest.raises(SystemExit):
        geometry_eval.main(["--data", str(sample_root), "--ransac-draws", "3,x"])
    with pytest.raises(LocalizeError, match="ransac_seed must be None or an integer >= 0, got -2"):
        geometry_eval.main(["--data", str(sample_root), "--ransac-draws", "-2"])
    geometry_eval.main(["--data", str(sample_root), "--guided-rounds", "none", "--json", str(out)])
    (g,) = json.loads(out.read_text())
    assert g["settings"]["guided_rounds"] == [] and r["settings"]["guided_rounds"] == [[10, 100], [3, 64]]
    with pytest.raises(LocalizeError, match="PnP guided rounds must be 'RADIUS:BITS,...'"):
        geometry_eval.main(["--data", str(sample_root), "--guided-rounds", "10"])
    geometry_eval.main(["--data", str(sample_root), "--retrieval", "truth", "--one-pass", "--json", str(out)])
    (t,) = json.loads(out.read_text())
    assert t["retrieval"] == "truth" and t["settings"]["retrieval"] == "descriptor" and not t["settings"]["second_pass"]


@pytest.mark.slow
def test_in_sample_gap_on_a_tiny_run(finetuned, tmp_path, capsys):
    out = tmp_path / "gap.json"
    in_sample_gap.main(["--workdir", str(finetuned), "--window", "2", "--json", str(out)])
    doc = json.loads(out.read_text())
    assert doc and all(set(r) == {"training frames", "unseen queries"} for r in doc.values())
    for r in doc.values():
        for v in r.values():
            assert np.all(np.isfinite(v["neighbour"] + v["head"])) and v["t_ratio"] == v["head"][0] / v["neighbour"][0]
    assert "training frames: neighbour" in capsys.readouterr().out
