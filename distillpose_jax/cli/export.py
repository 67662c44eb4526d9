"""``bin/export``: the distilled encoder and P1 as ONNX, verified with ONNX Runtime."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from distillpose_jax.cli.common import check_output_folder, command, scenes_for, whole_folder
from distillpose_jax.config import ConfigError
from distillpose_jax.data.pipeline import network_images, resize_for_network
from distillpose_jax.data.sevenscenes import load_color
from distillpose_jax.inference import load_model
from distillpose_jax.deploy.export import __doc__ as export_doc
from distillpose_jax.deploy.export import evenly_spaced, export, quantize_encoder


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="export", description=export_doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="fine-tuned or distilled workdir")
    ap.add_argument("--out", required=True)
    ap.add_argument("--check-images", nargs="*", default=[], help="real images to compare on as well")
    ap.add_argument("--int8", action="store_true", help="also write encoder.int8.onnx, calibrated on database images")
    ap.add_argument("--calibration", type=int, default=200,
                    help="--int8: how many training (database) frames to calibrate on, spread evenly (default 200)")
    ap.add_argument("--data", help="--int8: dataset to calibrate on (default: the one the model was trained on)")
    ap.add_argument("--scenes", help="--int8: comma-separated subset of scenes")
    args = ap.parse_args(argv)
    out = check_output_folder(Path(args.out), "export", [args.workdir])  # before any work
    model = load_model(args.workdir)
    real = [resize_for_network(load_color(p), model.image_size) for p in args.check_images]
    calib = None
    if args.int8:  # checked before any export
        _, scenes, _ = scenes_for(args.workdir, args.data, args.scenes)
        frames = [f for sc in scenes.values() for f in sc.train]
        if args.calibration < 1 or not frames:
            raise ConfigError(f"--calibration must be >= 1 and the data must have training frames, got "
                              f"{args.calibration} and {len(frames)} frames")
        calib = network_images([frames[i] for i in evenly_spaced(len(frames), args.calibration)], model.image_size)
    # The whole export (encoder, head, model.json, the int8 encoder) is built in a folder beside --out and
    # swapped in whole: an interrupted or failed export leaves the previous one as it was, and nothing else.
    with whole_folder(out, "export", [args.workdir]) as partial:
        meta = export(model, partial, np.stack(real) if real else None)
        info = quantize_encoder(partial, calib) if calib is not None else None
        stale = (out / "encoder.int8.onnx").is_file() and not (partial / "encoder.int8.onnx").is_file()
    if stale:  # made from the previous encoder: it does not outlive it
        print(f"note: removed {out / 'encoder.int8.onnx'} of the previous export (bin/export --int8 makes it again)",
              file=sys.stderr)
    print(f"wrote {out}/encoder.onnx, head.onnx, model.json; max |ONNX - JAX| = {meta['max_abs_diff']} "
          f"on {meta['checked_images']} images")
    if info:
        print(f"wrote {out}/encoder.int8.onnx: calibrated on {info['calibration_images']} database images; "
              f"descriptor error vs float32 median {info['descriptor_rel_err_median']:.2%}, "
              f"max {info['descriptor_rel_err_max']:.2%}")


cli = command(main)
