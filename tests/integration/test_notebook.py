"""examples/localize.ipynb runs top to bottom (it trains the tiny config when no workdir is given)."""

import os
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def test_localize_notebook_executes(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("DISTILLPOSE_NOTEBOOK_OUT", str(tmp_path / "runs"))
    monkeypatch.setenv("DISTILLPOSE_CACHE", os.environ.get("DISTILLPOSE_CACHE", str(tmp_path / "cache")))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(ROOT / "examples" / "localize.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "database frames" in out and "median" in out and "retrieved neighbour alone" in out
    assert (tmp_path / "runs" / "finetune-PL+PA+H" / "run.json").is_file()
