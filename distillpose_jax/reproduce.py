"""``bin/reproduce``: the whole study with one command, resumable.

data -> NN-Net pairs and CamNet quadruplets -> layerwise pretraining -> distillation and fine-tuning of
every variant of the paper's tables -> evaluation of every row (L4..L1 (PL), the NN-Net baseline, the
thumbnail floor, all fine-tuned variants) -> both tables (Markdown and JSON) and plots in ``--out``.

Each training stage lives in its own workdir under ``--out`` and resumes from its checkpoints, so a
finished stage costs only a check and an interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

VARIANTS = [(None, False), ("EA", False), ("EA", True), ("EF", False), ("EF", True), ("PA", False), ("PA", True),
            ("PF", False), ("PF", True), ("ATL", False), ("FTL", False)]
REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    from distillpose_jax.config import apply_overrides, load_config
    from distillpose_jax.data.pipeline import ImageStore
    from distillpose_jax.data.resolve import load_scenes
    from distillpose_jax.evaluate import evaluate_model, evaluate_thumbnail, run_evaluation
    from distillpose_jax.localization import load_model
    from distillpose_jax.train import loop

    ap = argparse.ArgumentParser(prog="reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="dataset in the 7-Scenes layout (default: the synthetic default)")
    ap.add_argument("--out", default="out/reproduce", help="where workdirs, tables and plots go")
    ap.add_argument("--quick", action="store_true", help="CPU-sized schedule (configs/default.py); else configs/paper.py")
    ap.add_argument("--config", help="use this config instead")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--variants", help="comma-separated subset, e.g. PL,PA+H,ATL (default: all eleven)")
    args = ap.parse_args(argv)
    cfg_path = args.config or str(REPO / "configs" / ("default.py" if args.quick else "paper.py"))
    cfg = apply_overrides(load_config(cfg_path), args.set)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = VARIANTS
    if args.variants:
        wanted = set(args.variants.split(","))
        variants = [v for v in VARIANTS if ("PL" + (f"+{v[0]}" if v[0] else "") + ("+H" if v[1] else "")).removeprefix("PL+") in wanted
                    or ("PL" + (f"+{v[0]}" if v[0] else "") + ("+H" if v[1] else "")) in wanted]
    timings: dict[str, float] = {}

    def timed(name, fn):
        t = time.perf_counter()
        print(f"== {name}", file=sys.stderr)
        result = fn()
        timings[name] = round(time.perf_counter() - t, 1)
        return result

    root, scenes = timed("data", lambda: load_scenes(cfg.data, args.data))
    pre = out / "pretrain"
    timed("pretrain", lambda: loop.run_pretrain(cfg, pre, args.data))
    ft_dirs = []
    for aux, h in variants:
        wd = loop.default_workdir("finetune", aux, h, root=str(out))
        timed(f"finetune {loop.run_name(aux, h)}", lambda wd=wd, aux=aux, h=h: loop.run_finetune(cfg, wd, pre, aux, h, args.data))
        ft_dirs.append(wd)
    store = ImageStore(scenes, cfg.data.image_size, progress=False)  # the training's image cache, shared by every row
    rows = [("nnnet", lambda: evaluate_model(load_model(pre, 4), scenes, "nnnet", name="NN-Net (ours)", store=store))]
    rows += [(f"L{l}", lambda l=l: evaluate_model(load_model(pre, l), scenes, store=store)) for l in (4, 3, 2, 1)]
    rows += [(str(wd), lambda wd=wd: evaluate_model(load_model(wd), scenes, store=store)) for wd in ft_dirs]
    rows.append(("thumb", lambda: evaluate_thumbnail(scenes, cfg.data.image_size, store)))
    md, results = timed("evaluate", lambda: run_evaluation(rows, scenes, str(root), str(out / "results.json"), str(out / "plots")))
    label = "synthetic data" if not (args.data or cfg.data.root) else f"data: {root}"
    (out / "tables.md").write_text(f"Results on {label} (config {Path(cfg_path).name}).\n\n{md}")
    summary = {"config": cfg_path, "data": str(root), "timings_s": timings, "tables": str(out / "tables.md"),
               "json": str(out / "results.json"), "plots": str(out / "plots"), "workdirs": [str(pre)] + [str(w) for w in ft_dirs]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(md)
    print("stage timings (s): " + ", ".join(f"{k} {v}" for k, v in timings.items()))
    print(f"results: {out / 'tables.md'}, {out / 'results.json'}, plots in {out / 'plots'}")
