"""study: a finished evaluation is reused only when what it came from is unchanged."""

import json

from distillpose_jax.eval.rows import finished_evaluation

SOURCES = {"data": "abc", "rows": ["nnnet", "L1", "out/finetune-PL+PA+H", "out/finetune-PL+PA+H top_k=10"],
           "models": {"out/pretrain": {"step": 24, "checksum": "11"}, "out/finetune-PL+PA+H": {"step": 8, "checksum": "22"}}}


def _finished(out, sources=SOURCES, tables="Results on synthetic data (config tiny).\n\n| Row |\n|---|\n"):
    out.mkdir(exist_ok=True)
    (out / "results.json").write_text(json.dumps({"rows": [], "sources": sources}))
    if tables is not None:
        (out / "tables.md").write_text(tables)


def test_the_same_sources_reuse_the_tables(tmp_path):
    _finished(tmp_path)
    assert finished_evaluation(tmp_path, json.loads(json.dumps(SOURCES))) == "| Row |\n|---|\n"


def test_a_changed_model_data_or_row_set_evaluates_again(tmp_path):
    _finished(tmp_path)
    retrained = json.loads(json.dumps(SOURCES))
    retrained["models"]["out/finetune-PL+PA+H"]["checksum"] = "33"
    assert finished_evaluation(tmp_path, retrained) is None
    assert finished_evaluation(tmp_path, {**SOURCES, "data": "abd"}) is None
    assert finished_evaluation(tmp_path, {**SOURCES, "rows": SOURCES["rows"][:-1]}) is None


def test_an_incomplete_or_unrecorded_evaluation_evaluates_again(tmp_path):
    _finished(tmp_path / "no-tables", tables=None)  # tables.md is written last: the evaluation did not finish
    assert finished_evaluation(tmp_path / "no-tables", SOURCES) is None
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "results.json").write_text(json.dumps({"rows": []}))  # from before sources were recorded
    (tmp_path / "old" / "tables.md").write_text("x\n\ny")
    assert finished_evaluation(tmp_path / "old", SOURCES) is None
    unreadable = {**SOURCES, "models": {**SOURCES["models"], "out/pretrain": None}}  # checkpoint_id found none
    _finished(tmp_path / "gone", sources=unreadable)
    assert finished_evaluation(tmp_path / "gone", unreadable) is None
    (tmp_path / "torn").mkdir()
    (tmp_path / "torn" / "results.json").write_text("{")
    (tmp_path / "torn" / "tables.md").write_text("x\n\ny")
    assert finished_evaluation(tmp_path / "torn", SOURCES) is None


def test_the_plan_counts_the_rows_evaluation_will_run(tiny_cfg, tmp_path, capsys):
    """The plan's row count is the rows' own (``eval.rows.evaluation_rows``): NN-Net only with world-frame labels,
    the extra rows of L1 (PL+PA+H), the thumbnail."""
    import re

    from distillpose_jax.config import apply_overrides
    from distillpose_jax.study import VARIANTS, run_study

    counts = {}
    for frame in ("world", "camera"):
        run_study(apply_overrides(tiny_cfg, [f"data.frame={frame}"]), tmp_path / frame, dry_run=True)
        counts[frame] = int(re.search(r"then (\d+) evaluated rows", capsys.readouterr().err).group(1))
    assert counts == {"world": 1 + 4 + len(VARIANTS) + 4 + 1, "camera": 4 + len(VARIANTS) + 4 + 1}
