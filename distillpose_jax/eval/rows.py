"""The rows an evaluation runs, in table order, and what its results come from: the one place that decides them
for ``bin/reproduce`` (``study.run_study``) and ``bin/evaluate``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

from distillpose_jax import row_names
from distillpose_jax.checkpoint import checkpoint_id
from distillpose_jax.data.sevenscenes import data_fingerprint
from distillpose_jax.eval.evaluate import evaluate_ensemble, evaluate_model, evaluate_thumbnail
from distillpose_jax.eval.metrics import RowResult
from distillpose_jax.inference import load_model
from distillpose_jax.localize_options import LocalizeOptions

if TYPE_CHECKING:
    from distillpose_jax.data.pipeline import ImageStore


def evaluation_rows(scenes, store: "ImageStore | None", *, pretrain=None, layers: Sequence[int] = (4, 3, 2, 1),
                    nnnet: bool = True, finetune: Sequence[tuple[str | Path, LocalizeOptions]] = (),
                    ensembles: Sequence[Sequence[str | Path]] = (), thumbnail: bool = True,
                    batch_size: int = 32) -> list[tuple[str, Callable[[], RowResult]]]:
    """The rows to evaluate, in table order, as (label, thunk): with ``pretrain`` the NN-Net baseline (when
    ``nnnet``) and 'L4..L1 (PL)' for ``layers``; one row per ``(workdir, LocalizeOptions)`` of ``finetune``
    (the default options are the workdir's own row, others its extra rows); one per ensemble; the
    thumbnail floor last. Models load when their row runs, so one row's weights are in memory at a time."""
    rows = []
    if pretrain is not None:
        if nnnet:
            rows.append(("nnnet", lambda: evaluate_model(load_model(pretrain, 4), scenes, LocalizeOptions("nnnet"),
                                                          batch_size, name=row_names.NNNET, store=store)))
        rows += [(f"L{layer}", lambda layer=layer: evaluate_model(load_model(pretrain, layer), scenes,
                                                                 batch_size=batch_size, store=store)) for layer in layers]
    rows += [(" ".join([str(wd)] + opts.settings_text()),
              lambda wd=wd, opts=opts: evaluate_model(load_model(wd), scenes, opts, batch_size, store=store))
             for wd, opts in finetune]
    rows += [(",".join(map(str, group)), lambda group=group: evaluate_ensemble([load_model(wd) for wd in group], scenes,
                                                                             batch_size=batch_size, store=store))
             for group in ensembles]
    if thumbnail:
        rows.append(("thumb", lambda: evaluate_thumbnail(scenes, store.size, store)))
    return rows


def evaluation_sources(scenes, rows: Sequence[tuple[str, Callable]], workdirs: Sequence[str | Path]) -> dict:
    """What an evaluation's results come from, recorded in its ``results.json``: the data's fingerprint, the
    rows' labels (workdirs and extra-row settings) and each workdir's newest checkpoint (step and weights
    checksum, ``checkpoint.checkpoint_id``)."""
    return {"data": data_fingerprint(scenes), "rows": [label for label, _ in rows],
            "models": {str(wd): checkpoint_id(wd) for wd in dict.fromkeys(map(str, workdirs))}}


def finished_evaluation(out: Path, sources: dict) -> str | None:
    """The Markdown tables of ``out``'s finished evaluation when its ``results.json`` records exactly ``sources``
    (and ``tables.md``, written last, exists), else None: a study run again evaluates only when a model, the
    data or the rows changed."""
    try:
        doc = json.loads((out / "results.json").read_text())
        tables = (out / "tables.md").read_text()
    except (OSError, ValueError):
        return None
    if doc.get("sources") != sources or None in sources["models"].values():
        return None
    return tables.partition("\n\n")[2]
