"""``bin/reproduce``: the whole study with one command, resumable (``distillpose_jax.study.run_study``).

data -> NN-Net pairs and CamNet quadruplets -> layerwise pretraining -> distillation and fine-tuning of
every variant of the paper's tables -> evaluation of every row (L4..L1 (PL), the NN-Net baseline, the
thumbnail floor, all fine-tuned variants, and for L1 (PL+PA+H) the extra rows '..., half step',
'..., gated' and '..., top-10 fusion' of ``cfg.localize``; with ``run.ensemble`` also each variant's ensemble over the pretraining seeds) -> both tables (Markdown and JSON) and plots in ``--out``.

Each training stage lives in its own workdir under ``--out`` and resumes from its checkpoints, so a
finished stage costs only a check and an interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import sys

from distillpose_jax.cli.common import add_config_flags, check_output_dir, command, config_from_flags
from distillpose_jax.study import run_study, select_variants


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/reproduce", help="where workdirs, tables and plots go")
    ap.add_argument("--quick", action="store_true",
                    help="CPU-sized schedule: config 'real' with --data, 'default' on the synthetic default; else 'paper'")
    add_config_flags(ap)
    ap.add_argument("--variants", help="comma-separated subset, e.g. PL,PA+H,ATL (default: all eleven)")
    ap.add_argument("--dry-run", action="store_true", help="print the data, how many NN-Net pairs and CamNet "
                    "quadruplets each scene's thresholds yield (adapted ones said so), the batch sizes and the plan; train nothing")
    args = ap.parse_args(argv)
    check_output_dir(args.out, "--out")
    args.config = args.config or (("real" if args.data else "default") if args.quick else "paper")
    print(f"config: {args.config}", file=sys.stderr)
    cfg = config_from_flags(args)
    summary = run_study(cfg, args.out, select_variants(args.variants), args.config, dry_run=args.dry_run)
    if summary.get("dry_run"):
        print("dry run: nothing trained")
        return
    print(summary["markdown"])
    print("stage timings (s): " + ", ".join(f"{k} {v}" for k, v in summary["timings_s"].items()))
    print(f"results: {summary['tables']}, {summary['json']}, plots in {summary['plots']}")


cli = command(main)
