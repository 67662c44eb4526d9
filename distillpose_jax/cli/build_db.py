"""``bin/build-db``: encode a scene's frames into a localization database."""

from __future__ import annotations

import argparse

from distillpose_jax.cli.common import check_output_file, command, scenes_for
from distillpose_jax.config import ConfigError
from distillpose_jax.inference import build_database, load_model


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="build-db", description="Encode a scene's frames into a localization database.")
    ap.add_argument("--workdir", required=True, help="trained model (finetune, distilled or pretrain workdir)")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--data", help="dataset folder (default: the one the model was trained on)")
    ap.add_argument("--layer", type=int, help="layer of a pretrained model (1-4; NN-Net uses 4)")
    ap.add_argument("--out", required=True, help="database file (.npz)")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--encoder", default="jax", help="jax (default), onnx (ONNX Runtime float32), or an exported "
                    "encoder file such as EXPORT/encoder.int8.onnx (the database of an int8 deployment)")
    ap.add_argument("--geometry", action="store_true",
                    help="also keep every frame's ORB keypoints, a bag of words and 3-D points (lifted with depth, "
                         "triangulated from the poses where a frame has none), for bin/localize --refine pnp")
    args = ap.parse_args(argv)
    check_output_file(args.out, "--out")
    _, scenes, _ = scenes_for(args.workdir, args.data, args.scene)  # first line: which data
    if args.scene not in scenes:
        raise ConfigError(f"--scene {args.scene!r} is not in the data ({', '.join(scenes)})")
    model = load_model(args.workdir, args.layer)
    sc = scenes[args.scene]
    db = build_database(model, sc.frames(args.split), scene=args.scene, batch_size=args.batch_size,
                        encoder=args.encoder, geometry=sc if args.geometry else None)
    db.save(args.out)
    print(f"wrote {args.out}: {len(db)} frames, {db.descriptors.shape[1]}-d descriptors, model {db.fingerprint}")
    if db.geometry is not None:
        print(db.geometry.report())


cli = command(main)
