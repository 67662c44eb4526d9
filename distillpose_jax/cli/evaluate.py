"""``bin/evaluate``: the paper's two tables for trained workdirs (rows from ``eval.rows.evaluation_rows``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from distillpose_jax.cli.common import check_not_an_input, check_output_dir, check_output_file, command, scenes_for
from distillpose_jax.data.pipeline import ImageStore
from distillpose_jax.eval.evaluate import run_evaluation
from distillpose_jax.eval.report import check_plot_folder
from distillpose_jax.config import ConfigError
from distillpose_jax.localize_options import FLAG_NAMES, LocalizeOptions, add_variant_flags
from distillpose_jax.pnp import settings as pnp_settings
from distillpose_jax.pnp.settings import PnPSettings
from distillpose_jax.eval.rows import evaluation_rows, evaluation_sources


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="evaluate", description="The paper's two tables for trained models.")
    ap.add_argument("--finetune", nargs="*", default=[], metavar="WORKDIR", help="fine-tuned (or distilled) workdirs: rows 'L1 (PL+...)'")
    ap.add_argument("--ensemble", nargs="+", action="append", default=[], metavar="WORKDIR",
                    help="a row for the ensemble variant: these workdirs localize together, their poses averaged "
                         "(repeat the flag for several ensembles)")
    ap.add_argument("--pretrain", metavar="WORKDIR", help="pretrained layerwise workdir: rows 'L4..L1 (PL)' and the NN-Net baseline")
    ap.add_argument("--layer", default="4,3,2,1", help="pretrained heads to evaluate (default 4,3,2,1)")
    ap.add_argument("--no-nnnet", action="store_true", help="skip the NN-Net baseline row")
    ap.add_argument("--no-thumbnail", action="store_true", help="skip the thumbnail floor row")
    ap.add_argument("--data", help="dataset in the 7-Scenes layout (default: the one the first model was trained on)")
    ap.add_argument("--scenes", help="comma-separated subset of scenes")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--plots", help="folder for error CDFs and top-down trajectories (PNG)")
    ap.add_argument("--tensorboard", metavar="DIR", help="also write the figures (and the plots, with --plots) as TensorBoard events here")
    add_variant_flags(ap, extra_rows=True)  # --head-step, --gate, --top-k, --refine (localize_options)
    pnp_settings.add_flags(ap)  # --pnp-candidates K, ...: the PnP row's settings (pnp/settings.py)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args(argv)
    check_output_file(args.json, "--json")
    for flag, folder in (("--plots", args.plots), ("--tensorboard", args.tensorboard)):
        check_output_dir(folder, flag)
    if args.plots:
        check_plot_folder(args.plots)  # a folder of the user's is refused before any evaluation
    try:
        layers = [int(x) for x in args.layer.split(",") if x.strip()]
    except ValueError:
        layers = []
    if not layers or any(not 1 <= x <= 4 for x in layers):
        raise ConfigError(f"--layer must be comma-separated heads among 1, 2, 3, 4, got {args.layer!r}")
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    named = args.finetune + ([args.pretrain] if args.pretrain else []) + [wd for group in args.ensemble for wd in group]
    check_not_an_input({"--json": args.json}, [Path(wd) / name for wd in named for name in ("run.json", "metrics.jsonl")])
    first = named[0] if named else None
    if first is None:
        raise ConfigError("nothing to evaluate: give --finetune WORKDIR ..., --pretrain WORKDIR and/or --ensemble WORKDIR ...")
    root, scenes, cfg = scenes_for(first, args.data, args.scenes)

    LocalizeOptions(head_step=1.0 if args.head_step is None else args.head_step, gate=args.gate,  # each extra row's
                    top_k=1 if args.top_k is None else args.top_k).check(FLAG_NAMES)
    pnp = pnp_settings.from_flags(args)
    extras = [opts for opts, v in ((LocalizeOptions(head_step=args.head_step), args.head_step),
                                   (LocalizeOptions(gate=args.gate), args.gate), (LocalizeOptions(top_k=args.top_k), args.top_k),
                                   (LocalizeOptions(refine=args.refine, pnp=pnp if pnp != PnPSettings() else None), args.refine))
              if v is not None]
    store = ImageStore(scenes, cfg.data.image_size)  # decoded once, shared by every row
    rows = evaluation_rows(scenes, store, pretrain=args.pretrain, layers=layers,
                           nnnet=not args.no_nnnet, finetune=[(wd, opts) for wd in args.finetune for opts in [LocalizeOptions()] + extras],
                           ensembles=args.ensemble, thumbnail=not args.no_thumbnail, batch_size=args.batch_size)
    sources = evaluation_sources(scenes, rows, named) if args.json else None
    md, _ = run_evaluation(rows, scenes, str(root), args.json, args.plots, args.tensorboard, sources)
    print(md)
    if args.json:
        print(f"wrote {args.json}", file=sys.stderr)


cli = command(main)
