"""``bin/train``: layerwise pretraining, distillation and auxiliary fine-tuning."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from distillpose_jax.config import AUX_CHOICES, ConfigError, apply_overrides, load_config


def parse(argv=None):
    ap = argparse.ArgumentParser(prog="train", description=__doc__)
    ap.add_argument("--stage", required=True, choices=("pretrain", "distill", "finetune"))
    ap.add_argument("--aux", help=f"auxiliary loss for finetune: one of {', '.join(AUX_CHOICES)} (omit for plain PL)")
    ap.add_argument("--homoscedastic", action="store_true", help="learnable log-variance weighting of PL and the aux loss")
    ap.add_argument("--data", help="dataset in the 7-Scenes layout (default: the synthetic default, generated once)")
    ap.add_argument("--workdir", help="default: runs/pretrain, runs/finetune-PL+AUX[+H], runs/distilled")
    ap.add_argument("--from", dest="from_dir", help="pretrain workdir to distill (default: the latest under runs/)")
    ap.add_argument("--init", help="imagenet=PATH: torchvision resnet34 weights (.pth, .npz, .safetensors) for pretraining")
    ap.add_argument("--config", help="Python config file (default: configs/default.py)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field (repeatable)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def main(argv=None) -> None:
    from distillpose_jax import parallel

    args = parse(argv)
    parallel.maybe_initialize_distributed()
    cfg = apply_overrides(load_config(args.config), args.set)
    if args.aux is not None and args.aux not in AUX_CHOICES:
        raise ConfigError(f"--aux must be one of {', '.join(AUX_CHOICES)}, got {args.aux!r}")
    if args.stage != "finetune" and (args.aux or args.homoscedastic):
        raise ConfigError("--aux and --homoscedastic belong to --stage finetune")
    if args.stage != "pretrain" and args.init:
        raise ConfigError("--init applies to --stage pretrain (fine-tuning starts from the pretrain checkpoint)")
    init = None
    if args.init:
        kind, eq, path = args.init.partition("=")
        if kind != "imagenet" or not eq:
            raise ConfigError(f"--init expects imagenet=PATH, got {args.init!r}")
        init = path
    from distillpose_jax.train import loop

    progress = not args.quiet
    if args.stage == "pretrain":
        workdir = Path(args.workdir) if args.workdir else loop.default_workdir("pretrain")
        out = loop.run_pretrain(cfg, workdir, args.data, init, progress)
    elif args.stage == "distill":
        from distillpose_jax.localization import save_variables

        from_dir = Path(args.from_dir) if args.from_dir else loop.find_latest_pretrain()
        workdir = Path(args.workdir) if args.workdir else Path("runs") / "distilled"
        variables = loop.distill(from_dir, cfg)
        save_variables(workdir, variables, cfg, source=str(from_dir))
        print(f"distilled {from_dir} (stage 1 + P1) into {workdir}")
        return
    else:
        workdir = Path(args.workdir) if args.workdir else loop.default_workdir("finetune", args.aux, args.homoscedastic)
        out = loop.run_finetune(cfg, workdir, args.from_dir, args.aux, args.homoscedastic, args.data, progress)
    val = out.get("val", {})
    summary = "  ".join(f"{k} {v:.3f}" for k, v in sorted(val.items()))
    print(f"done: {workdir} at step {out['step']}; held-out medians (m, deg): {summary}")
    sys.stdout.flush()
