"""``bin/train``: layerwise pretraining, distillation and auxiliary fine-tuning.

Every flag but ``--stage``, ``--workdir``, ``--from`` and ``--quiet`` is a shorthand for a config field:
``--aux`` = aux.name, ``--homoscedastic`` = aux.homoscedastic, ``--init`` = model.init, ``--data`` = data.root.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from distillpose_jax.infra import parallel
from distillpose_jax.auxiliary import AUX_NAMES
from distillpose_jax.checkpoint import save_variables
from distillpose_jax.workdir import default_workdir, find_latest_pretrain
from distillpose_jax.cli.common import add_config_flags, check_output_dir, command, config_from_flags
from distillpose_jax.config import ConfigError
from distillpose_jax.train import distill, run_finetune, run_pretrain


def parse(argv=None):
    ap = argparse.ArgumentParser(prog="train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage", required=True, choices=("pretrain", "distill", "finetune"))
    ap.add_argument("--aux", choices=AUX_NAMES, help="auxiliary loss for finetune (aux.name; omit for plain PL)")
    ap.add_argument("--homoscedastic", action="store_true", help="learnable log-variance weighting (aux.homoscedastic)")
    ap.add_argument("--init", help="imagenet=PATH: torchvision resnet34 weights for pretraining (model.init)")
    ap.add_argument("--workdir", help="default: runs/pretrain, runs/finetune-PL+AUX[+H], runs/distilled")
    ap.add_argument("--from", dest="from_dir", help="pretrain workdir to distill (default: the latest under runs/)")
    add_config_flags(ap)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def main(argv=None) -> None:
    args = parse(argv)
    check_output_dir(args.workdir, "--workdir")
    parallel.maybe_initialize_distributed()
    if args.stage != "finetune" and (args.aux or args.homoscedastic):
        raise ConfigError("--aux and --homoscedastic belong to --stage finetune")
    if args.stage != "pretrain" and args.init:
        raise ConfigError("--init applies to --stage pretrain (fine-tuning starts from the pretrain checkpoint)")
    shorthands = {}
    if args.aux:
        shorthands["aux.name"] = args.aux
    if args.homoscedastic:
        shorthands["aux.homoscedastic"] = "true"
    if args.init:
        shorthands["model.init"] = args.init
    cfg = config_from_flags(args, shorthands)
    progress = not args.quiet
    workdir = Path(args.workdir) if args.workdir else default_workdir(args.stage, cfg)
    if args.stage == "pretrain":
        out = run_pretrain(cfg, workdir, progress)
    elif args.stage == "distill":
        from_dir = Path(args.from_dir) if args.from_dir else find_latest_pretrain()
        save_variables(workdir, distill(from_dir, cfg), cfg, source=str(from_dir))
        print(f"distilled {from_dir} (stage 1 + P1) into {workdir}")
        return
    else:
        out = run_finetune(cfg, workdir, args.from_dir, progress)
    val = out.get("val", {})
    summary = "  ".join(f"{k} {v:.3f}" for k, v in sorted(val.items()))
    if parallel.is_primary():
        print(f"done: {workdir} at step {out['step']}; held-out medians (m, deg): {summary}")
    sys.stdout.flush()


cli = command(main)
