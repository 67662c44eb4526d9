"""``bin/convert-weights``: check a torchvision resnet34 file and write it as .npz (no torch needed later)."""

from __future__ import annotations

import argparse

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax.cli.common import command
from distillpose_jax.convert import convert_resnet34, read_state_dict
from distillpose_jax.models import count_params


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="convert-weights", description=__doc__)
    p.add_argument("weights", help="torchvision resnet34 state dict (.pth, .npz or .safetensors)")
    p.add_argument("--out", help="write the checked state dict as .npz here")
    p.add_argument("--stages", type=int, default=4, help="encoder stages to check (1-4)")
    args = p.parse_args(argv)
    sd = read_state_dict(args.weights)
    enc = convert_resnet34(sd, args.stages, source=args.weights)
    print(f"{args.weights}: fits a {args.stages}-stage encoder; {count_params(enc['params']):,} parameters, "
          f"{count_params(enc['batch_stats']):,} BatchNorm statistics")
    if args.out:
        if not args.out.endswith(".npz"):  # as np.savez names a path without the suffix
            args.out += ".npz"
        atomic.savez(args.out, **{k: np.asarray(v) for k, v in sd.items()})
        print(f"wrote {args.out}; use it with: bin/train --stage pretrain --init imagenet={args.out}")


cli = command(main)
