"""``bin/export``: the distilled encoder and P1 as ONNX, verified with ONNX Runtime."""

from __future__ import annotations

import argparse

import numpy as np

from distillpose_jax.cli.common import command
from distillpose_jax.data.pipeline import resize_for_network
from distillpose_jax.data.sevenscenes import load_color
from distillpose_jax.inference import load_model
from distillpose_jax.inference.export import __doc__ as export_doc
from distillpose_jax.inference.export import export


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="export", description=export_doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="fine-tuned or distilled workdir")
    ap.add_argument("--out", required=True)
    ap.add_argument("--check-images", nargs="*", default=[], help="real images to compare on as well")
    args = ap.parse_args(argv)
    model = load_model(args.workdir)
    real = [resize_for_network(load_color(p), model.image_size) for p in args.check_images]
    meta = export(model, args.out, np.stack(real) if real else None)
    print(f"wrote {args.out}/encoder.onnx, head.onnx, model.json; max |ONNX - JAX| = {meta['max_abs_diff']} "
          f"on {meta['checked_images']} images")


cli = command(main)
