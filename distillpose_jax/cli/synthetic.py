"""``bin/make-synthetic``: write procedural scenes in the 7-Scenes layout (all or nothing: built beside ``--out``
and renamed into place, so a failed or interrupted run leaves a previous ``--out`` whole and nothing else)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from distillpose_jax.cli.common import check_output_folder, command, whole_folder
from distillpose_jax.data.sevenscenes import load_dataset
from distillpose_jax.data.synthetic import SyntheticConfig, generate_dataset


def summarize(root) -> str:
    lines = [f"{'scene':<12} {'train':>6} {'test':>6} {'size':>9}  sequences (train | test)"]
    for name, scene in load_dataset(root).items():
        seq = lambda fr: ",".join(sorted({f.sequence for f in fr}))  # noqa: E731
        lines.append(
            f"{name:<12} {len(scene.train):>6} {len(scene.test):>6} {scene.intrinsics.width:>4}x{scene.intrinsics.height:<4}"
            f"  {seq(scene.train)} | {seq(scene.test)}"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    defaults = SyntheticConfig()
    p = argparse.ArgumentParser(prog="make-synthetic", description=__doc__)
    p.add_argument("--out", required=True, help="output folder (one sub-folder per scene)")
    for f in dataclasses.fields(SyntheticConfig):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(getattr(defaults, f.name)), default=getattr(defaults, f.name))
    p.add_argument("--workers", type=int, default=None, help="render processes (default: one per core)")
    args = p.parse_args(argv)
    cfg = SyntheticConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SyntheticConfig)})
    out = check_output_folder(Path(args.out), "make-synthetic")  # before any rendering
    with whole_folder(out, "make-synthetic") as partial:
        generate_dataset(partial, cfg, workers=args.workers)
    print(summarize(out))



cli = command(main)
