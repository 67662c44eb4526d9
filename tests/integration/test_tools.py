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
    assert 0 < r["pnp_used"] <= 1 and set(r["usable_frame_recall"]) == {"bow", "bow_by_score", "thumbnail"}
    assert r["usable_frame_recall"]["bow"] == r["usable_frame_recall"]["bow_by_score"]  # not grouped by default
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


def test_the_scale_section_grows_a_real_room_with_distractors(sample_root, capsys):
    """``bin/benchmark --section scale``: the room's 14 real frames, then 40 and 60 with distractors that are never
    usable (placed far away), solved with pose-group ranking; every figure of each size present and in range (the
    recall of both rankings); a size below the room refused."""
    from distillpose_jax.config import ConfigError
    from distillpose_jax.pnp.settings import PnPSettings
    from tools import bench_scale

    r = bench_scale.scale_section(str(sample_root), sizes=(14, 40, 60), progress=False,
                                  settings=PnPSettings(group_frames=30))
    assert r["room_frames"] == 14 and r["queries"] == 6 and list(r["sizes"]) == ["14", "40", "60"]
    for n, s in r["sizes"].items():
        assert s["frames"] == int(n) and s["words"] == 64 ** 2
        assert 0 < s["orb_ms"] and 0 < s["total_ms"] <= s["total_p90_ms"] * 1.0001
        assert 0 <= s["within_10cm_10deg"] <= 1 and all(0 <= v <= 1 for v in s["usable_recall"].values())
        assert all(0 <= v <= 1 for v in s["usable_recall_by_score"].values())  # beside the grouped ranking
        assert 0 < s["memory_bytes_per_frame"] and 0 < s["disk_bytes_per_frame"]
    # distractors are far from every query: the recall at 10 can only fall as they are added, never rise
    assert r["sizes"]["60"]["usable_recall"][10] <= r["sizes"]["14"]["usable_recall"][10]
    with pytest.raises(ConfigError, match="fewer than the room's own 14"):
        bench_scale.scale_section(str(sample_root), sizes=(10,), progress=False)


def test_distractors_are_other_places():
    """A distractor is the source mirrored and / or inverted, cropped and zoomed: its pixels map back to the source."""
    from tools import bench_scale

    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for family in bench_scale.FAMILIES:
        out, back = bench_scale.transform(img, family, 1.0, np.random.default_rng(1))
        uv = np.array([[3.0, 5.0], [60.0, 40.0]])
        src = back(uv)
        for (u, v), (x, y) in zip(uv.astype(int), np.round(src).astype(int)):
            want = img[y, x]
            want = 255 - want if "invert" in family else want
            np.testing.assert_array_equal(out[v, u], want)


def test_distractor_rooms_keep_the_rooms_walk_one_place_each(sample_root):
    """Each transformed copy of the room (a block of the room's frame count) is the room's walk moved as one to its
    own place, ``SPACING`` or more from the room and from every other copy."""
    from distillpose_jax.data.sevenscenes import load_dataset
    from tools import bench_scale

    sc = next(s for s in load_dataset(str(sample_root)).values() if s.test)
    n = len(sc.train)
    extra = bench_scale.distractors(sc, 2 * n + 1, progress=False)
    moved = np.stack([e[4][:3, 3] - sc.train[i % n].pose[:3, 3] for i, e in enumerate(extra)])
    for block in range(3):
        offsets = moved[block * n:(block + 1) * n]
        np.testing.assert_allclose(offsets, np.broadcast_to(offsets[0], offsets.shape), atol=1e-9)
    ends = moved[[0, n, 2 * n]]
    gaps = [np.linalg.norm(ends[a] - ends[b]) for a in range(3) for b in range(a)] + list(np.linalg.norm(ends, axis=1))
    assert min(gaps) >= bench_scale.SPACING


def test_benchmark_scale_takes_the_pnp_flags(monkeypatch, tmp_path):
    """``bin/benchmark --section scale --pnp-group-frames 30``: the section's queries get those settings."""
    from tools import benchmark

    seen = {}

    def fake(data, sizes, settings=None):
        seen.update(data=data, sizes=sizes, settings=settings)
        return {}

    monkeypatch.setattr(benchmark, "scale_section", fake)
    benchmark.main(["--section", "scale", "--data", str(tmp_path), "--scale-sizes", "1000", "--pnp-group-frames", "30",
                    "--pnp-one-pass"])
    assert seen["sizes"] == (1000,) and seen["settings"].group_frames == 30 and not seen["settings"].second_pass


def test_usable_frames_is_the_recalls_test_of_both_tools():
    """``bench_scale.usable_frames`` (also tools/geometry_eval.py's recall): under 0.5 m and under 30 deg, both strict,
    against a plain loop over the frames with scipy's rotation angle."""
    from scipy.spatial.transform import Rotation

    from tools import bench_scale

    rng = np.random.default_rng(0)
    db_t = rng.uniform(-1, 1, (500, 3))
    db_q = rng.normal(size=(500, 4)) * [6, 1, 1, 1]
    db_q /= np.linalg.norm(db_q, axis=1, keepdims=True)
    t, q = np.zeros(3), np.array([1.0, 0, 0, 0])
    slow = [np.linalg.norm(tt - t) < 0.5 and np.degrees((Rotation.from_quat(qq[[1, 2, 3, 0]]).inv()
                                                         * Rotation.from_quat(q[[1, 2, 3, 0]])).magnitude()) < 30
            for tt, qq in zip(db_t, db_q)]
    assert 0 < sum(slow) < len(slow)
    np.testing.assert_array_equal(bench_scale.usable_frames(db_t, db_q, t, q), slow)
    half = np.array([np.cos(np.radians(7.5)), 0, np.sin(np.radians(7.5)), 0])  # 15 deg from q
    assert bench_scale.usable_frames(np.array([[0.49, 0, 0], [0.5, 0, 0], [0.1, 0, 0]]),
                                     np.array([q, q, half]), t, q).tolist() == [True, False, True]
