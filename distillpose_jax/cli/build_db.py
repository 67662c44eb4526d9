"""``bin/build-db``: a scene's frames as a localization database.

Without ``--workdir`` the database is geometric (no model, no training): every frame's ORB keypoints, a bag of
words and 3-D points, lifted with depth or triangulated from the poses, which ``bin/localize --db DB`` solves queries
against by PnP. With ``--workdir`` it also holds the trained model's descriptors (the paper's localizer), and
``--geometry`` adds the same block for ``--refine pnp``. A geometry block built from the same frames (the existing
``--out``, or ``--geometry-from DB``) is reused rather than computed again.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from distillpose_jax.cli.common import check_not_an_input, check_output_file, command, scenes_for
from distillpose_jax.config import ConfigError
from distillpose_jax.data.resolve import load_scenes_from
from distillpose_jax.inference import Database, build_database, load_model
from distillpose_jax.inference.model import LocalizeError

# Flags that only mean something with a model: refused without --workdir, by name.
MODEL_FLAGS = {"layer": "--layer", "encoder": "--encoder", "batch_size": "--batch-size"}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="build-db", description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", help="trained model (finetune, distilled or pretrain workdir); without it the database "
                                      "is geometric: PnP alone, no training needed")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--data", help="dataset folder (7-Scenes layout; default with --workdir: the one the model was "
                                   "trained on)")
    ap.add_argument("--layer", type=int, help="layer of a pretrained model (1-4; NN-Net uses 4)")
    ap.add_argument("--out", required=True, help="database file (.npz)")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--encoder", help="jax (default), onnx (ONNX Runtime float32), or an exported encoder file such as "
                                      "EXPORT/encoder.int8.onnx (the database of an int8 deployment)")
    ap.add_argument("--geometry", action="store_true",
                    help="also keep every frame's ORB keypoints, a bag of words and 3-D points (lifted with depth, "
                         "triangulated from the poses where a frame has none), for bin/localize --refine pnp (always "
                         "on without --workdir)")
    ap.add_argument("--geometry-from", metavar="DB", help="reuse this database's geometry block where it was built from "
                                                          "the same frames (default: the existing --out's)")
    args = ap.parse_args(argv)
    check_output_file(args.out, "--out")
    if not args.workdir:
        given = [flag for name, flag in MODEL_FLAGS.items() if getattr(args, name) is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: options of the model's descriptors; without --workdir the database is "
                              "geometric (give --workdir to encode with a model)")
        if not args.data:
            raise ConfigError("without --workdir give --data ROOT: the dataset (7-Scenes layout, e.g. from "
                              "bin/import-scene) whose frames the database holds")
        _, scenes = load_scenes_from(args.data, args.scene)
    else:
        _, scenes, _ = scenes_for(args.workdir, args.data, args.scene)  # first line: which data
    if args.scene not in scenes:
        raise ConfigError(f"--scene {args.scene!r} is not in the data ({', '.join(scenes)})")
    geometry = args.geometry or not args.workdir
    reuse = reusable(args.geometry_from or args.out, explicit=bool(args.geometry_from)) if geometry else None
    model = load_model(args.workdir, args.layer) if args.workdir else None
    sc = scenes[args.scene]
    check_not_an_input({"--out": args.out}, [p for f in sc.train + sc.test for p in (f.color_path, f.depth_path)])
    start = time.perf_counter()
    db = build_database(model, sc.frames(args.split), scene=args.scene, batch_size=args.batch_size or 64,
                        encoder=args.encoder or "jax", geometry=sc if geometry else None, reuse=reuse)
    db.save(args.out)
    took = time.perf_counter() - start
    if model is None:
        print(f"wrote {args.out}: {len(db)} frames, geometric (no model), in {took:.0f} s")
    else:
        print(f"wrote {args.out}: {len(db)} frames, {db.descriptors.shape[1]}-d descriptors, model {db.fingerprint}, "
              f"in {took:.0f} s")
    if db.geometry is not None:
        reused = reuse is not None and db.geometry is reuse.geometry
        print(db.geometry.report() + (f" (reused from {args.geometry_from or args.out}: the same frames)" if reused else ""))
        if db.geometry.capture is not None:
            print(f"camera: the capture's {db.geometry.capture.describe()}: a photo of that camera is undistorted before "
                  "PnP (bin/localize --query-camera)")
    if model is None:
        print(f"next: bin/localize --db {args.out} PHOTO.jpg [--json poses.json --tum poses.txt --colmap DIR]")


def reusable(path: str, explicit: bool) -> Database | None:
    """The database at ``path`` whose geometry block may be reused (``build_database``'s ``reuse``), or None;
    an existing ``--out`` that is not a readable database is simply rebuilt, a ``--geometry-from`` one refused."""
    if not Path(path).is_file():
        if explicit:
            raise ConfigError(f"{path}: --geometry-from names no file")
        return None
    try:
        return Database.load(path)
    except LocalizeError as e:
        if explicit:
            raise
        print(f"note: {path}: its geometry is not reused ({e})", file=sys.stderr)
        return None


cli = command(main)
