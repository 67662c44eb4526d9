"""Evaluation metrics: the head gain and the tables that report it."""

import numpy as np

from distillpose_jax.eval.metrics import RowResult, head_gain, scene_metrics
from distillpose_jax.eval.tables import markdown_tables


def test_head_gain_by_hand():
    e_rt, e_rr = np.array([0.2, 0.2, 0.2, 0.2]), np.array([5.0, 5.0, 5.0, 5.0])
    e_t, e_r = np.array([0.1, 0.3, 0.2, 0.15]), np.array([5.0, 4.0, 6.0, 9.0])
    g = head_gain(e_rt, e_rr, e_t, e_r)
    # scores (t/0.1 + r/10): retrieval 2.5 each; regression 1.5, 3.4, 2.6, 2.4 -> two better
    assert g["better_fraction"] == 0.5
    assert g["t_better_fraction"] == 0.5 and g["r_better_fraction"] == 0.25
    np.testing.assert_allclose(g["median_delta_t_m"], np.median([-0.1, 0.1, 0.0, -0.05]))
    np.testing.assert_allclose(g["median_delta_r_deg"], np.median([0.0, -1.0, 1.0, 4.0]))
    same = head_gain(e_rt, e_rr, e_rt, e_rr)  # the identity head (thumbnail row) never counts as better
    assert same["better_fraction"] == 0.0 and same["median_delta_t_m"] == 0.0


def test_ensemble_members_must_share_the_input_size():
    import pytest

    from distillpose_jax.eval.evaluate import evaluate_ensemble
    from distillpose_jax.inference import LocalizeError
    from distillpose_jax.inference.model import random_model

    with pytest.raises(LocalizeError, match=r"^ensemble members have different input sizes \[32, 64\]: distilled 32, distilled 64$"):
        evaluate_ensemble([random_model("distilled", 32), random_model("distilled", 64)], {})


def test_head_gain_reaches_the_tables():
    t = np.zeros((3, 3))
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    m, raw = scene_metrics(t, q, t + [0.2, 0, 0], q, t + [0.1, 0, 0], q)
    assert m["head_gain"]["better_fraction"] == 1.0 and m["retrieval_thresholds"]["25cm_10deg"] == 1.0
    md = markdown_tables([RowResult("L1 (PL+PA+H)", "distilled", "", {"s": m}, {"s": raw})], with_paper=False)
    assert "**Head gain" in md and "| L1 (PL+PA+H) | 100% | 100% | 0% | -0.100 m | +0.00° |" in md


def test_a_capture_of_unknown_scale_is_reported_in_its_units(tmp_path):
    """intrinsics.json "units": "units" (an SfM model without --scale): the tables say so and never print metres;
    a scene named like a 7-Scenes scene but with its own intrinsics.json gets no paper column; a bad unit is
    refused in one line."""
    import pytest

    from distillpose_jax.infra import atomic
    from distillpose_jax.data.cameras import Intrinsics, read_units, write_intrinsics
    from distillpose_jax.data.sevenscenes import DatasetError
    from distillpose_jax.eval.report import is_seven_scenes, scene_units

    t = np.zeros((3, 3))
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    m, raw = scene_metrics(t, q, t + [0.2, 0, 0], q, t + [0.1, 0, 0], q)
    md = markdown_tables([RowResult("L1 (PL+PA+H)", "distilled", "", {"s": m}, {"s": raw})], with_paper=False, units="units")
    assert md.startswith("Translations are in the capture's own units (its scale is unknown), not metres")
    assert "0.1 units, 0.00°" in md and "-0.100 units" in md and "0.10m" not in md
    write_intrinsics(tmp_path, Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480), units="units")
    assert read_units(tmp_path) == "units"

    class Scene:
        units, seven_scenes_layout = "units", False

    assert scene_units({"office": Scene()}) == "units" and not is_seven_scenes({"office": Scene()})
    atomic.write_json(tmp_path / "intrinsics.json", {"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 2, "height": 2,
                                                     "units": "feet"})
    with pytest.raises(DatasetError) as e:
        read_units(tmp_path)
    assert str(e.value) == f'{tmp_path / "intrinsics.json"}: "units" must be "m" or "units" (unknown scale), got \'feet\''


def test_the_error_cdfs_show_the_rows_a_reader_compares(tmp_path, monkeypatch):
    """The paper's row, the PnP row and the thumbnail in colour with their names; every other row thin and grey
    under one legend entry; a log error axis where the PnP row's errors are 100x smaller; the capture's unit."""
    from distillpose_jax.eval import plots

    rng = np.random.default_rng(0)
    t = rng.normal(size=(40, 3))
    q = np.tile([1.0, 0, 0, 0], (40, 1))

    def row(name, scale):
        m, raw = scene_metrics(t, q, t + scale, q, t + scale * rng.uniform(0.5, 1.5, (40, 3)), q)
        return RowResult(name, "distilled", "", {"s": m}, {"s": raw})

    rows = [row("Thumbnail (floor)", 0.3), row("L1 (PL+PA+H)", 0.2), row("L1 (PL+PA+H), PnP on database depth", 0.002),
            row("L1 (PL+PA)", 0.25), row("L1 (PL+FL)", 0.22)]
    seen = {}
    monkeypatch.setattr(plots.atomic, "savefig", lambda fig, path, **k: seen.setdefault("fig", fig))
    plots.plot_cdfs(rows, tmp_path / "cdf.png", units="units")
    fig = seen["fig"]
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_xlabel() == "translation error (the capture's units)"
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert sorted(legend) == sorted(["Thumbnail (floor)", "L1 (PL+PA+H)", "L1 (PL+PA+H), PnP on database depth",
                                     "the other rows"])
    grey = [ln for ln in ax.get_lines() if ln.get_color() == "0.7" and len(ln.get_xdata())]
    assert len(grey) == 2 and all(ln.get_linewidth() < 1 for ln in grey)
    assert not plots.log_scale([0.2, 0.25, 0.3])


def test_a_trajectory_shows_the_papers_row_and_the_pnp_row_and_never_zigzags():
    from distillpose_jax.eval import plots

    rows = [RowResult(n, k, "", {}, {}) for n, k in (("L1 (PL, fine-tuned)", "distilled"), ("L1 (PL+PA+H)", "distilled"),
                                                      ("L1 (PL+PA+H), PnP on triangulated points", "distilled"),
                                                      ("Thumbnail (floor)", "thumbnail"))]
    assert [r.name for r in plots.trajectory_rows(rows)] == ["L1 (PL+PA+H)", "L1 (PL+PA+H), PnP on triangulated points"]
    orbit = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5, 0, 0], [5.1, 0, 0]], float)  # a jump across the arc
    assert [len(p) for p in plots.walk_segments(orbit)] == [3, 2]
