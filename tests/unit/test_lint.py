"""The lint the project holds itself to ([tool.ruff] in pyproject.toml), run as part of the suite."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_ruff_finds_nothing():
    pytest.importorskip("ruff", reason="ruff is in the test extra (pip install -e '.[test]')")
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", str(ROOT)], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-1000:]


def test_every_docs_section_reference_names_a_section_that_exists():
    """``docs/results.md, "Section"`` in a docstring, comment or doc must lead a reader to a heading of that file."""
    import re

    headings = {p.name: [line for line in p.read_text().splitlines() if line.startswith("#")]
                for p in (ROOT / "docs").glob("*.md")}
    files = [*(ROOT / "distillpose_jax").rglob("*.py"), *(ROOT / "tools").glob("*.py"), *(ROOT / "docs").glob("*.md"),
             ROOT / "README.md"]
    missing = [f"{p.relative_to(ROOT)}: {doc} \"{name}\""
               for p in files for doc, name in re.findall(r'(\w+\.md)[,:]? "([^"]+)"', p.read_text())
               if doc in headings and not any(" ".join(name.split()) in h for h in headings[doc])]  # wrapped in a docstring
    assert not missing, "\n".join(missing)


def test_every_notebook_cell_has_its_own_id():
    """nbformat 4.5 requires a cell id; nbformat fills a missing one in with a warning today and will refuse it."""
    import json

    for path in sorted(ROOT.glob("examples/*.ipynb")):
        nb = json.loads(path.read_text())
        ids = [c.get("id") for c in nb["cells"]]
        assert (nb["nbformat"], nb["nbformat_minor"]) >= (4, 5) and None not in ids and len(set(ids)) == len(ids), path
