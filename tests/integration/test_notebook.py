"""examples/localize.ipynb runs top to bottom on the suite's tiny fine-tuned workdir (its training cell, the
same run_pretrain / run_finetune calls, is what the other integration tests exercise)."""

import os
import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def test_localize_notebook_executes(finetuned, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("DISTILLPOSE_NOTEBOOK_WORKDIR", str(finetuned))
    monkeypatch.setenv("DISTILLPOSE_NOTEBOOK_OUT", str(tmp_path / "runs"))
    monkeypatch.setenv("DISTILLPOSE_CACHE", os.environ["DISTILLPOSE_CACHE"])  # where tiny_cfg put the data
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(ROOT / "examples" / "localize.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "database frames" in out and "median" in out and "retrieved neighbour alone" in out
    assert "thumbnail floor:" in out
    # the accurate path's row beats the retrieved neighbour and the thumbnail on the same queries (medians in m)
    median = {k: float(re.search(rf"{k}:\s+median ([0-9.]+) m", out).group(1))
              for k in ("PnP on database depth", "retrieved neighbour", "thumbnail floor")}
    assert median["PnP on database depth"] < min(median["retrieved neighbour"], median["thumbnail floor"]), median
