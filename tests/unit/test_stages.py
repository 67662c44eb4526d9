"""Seed selection reads each run's last validation line and picks the lowest t / 0.1 m + r / 10 deg of P1."""

import json

import pytest

from distillpose_jax.workdir import WorkdirError
from distillpose_jax.train import select_pretrain, validation_score


def _run(path, lines):
    path.mkdir()
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return path


def test_select_pretrain_uses_the_last_p1_validation(tmp_path):
    a = _run(tmp_path / "a", [{"step": 1, "loss": 3.0}, {"step": 2, "val": {"P1_t": 0.10, "P1_r": 9.0, "P4_t": 0.01, "P4_r": 1.0}},
                              {"step": 3, "val": {"P1_t": 0.20, "P1_r": 5.0, "P4_t": 0.01, "P4_r": 1.0}}])  # score 2.5
    b = _run(tmp_path / "b", [{"step": 3, "val": {"P1_t": 0.15, "P1_r": 6.0, "P4_t": 0.5, "P4_r": 20.0}}])  # score 2.1
    best, scores = select_pretrain([a, b])
    assert best == b and [round(s["score"], 6) for s in scores] == [2.5, 2.1]
    assert validation_score(a, "P4")["score"] == pytest.approx(0.2)


def test_select_pretrain_refuses_a_run_without_validation(tmp_path):
    c = _run(tmp_path / "c", [{"step": 1, "loss": 3.0}])
    with pytest.raises(WorkdirError, match=r"c: no validation line for P1 in metrics.jsonl \(has it finished training\?\)$"):
        select_pretrain([c])
    with pytest.raises(WorkdirError, match="no validation line"):
        validation_score(tmp_path / "missing")
