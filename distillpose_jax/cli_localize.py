"""``bin/evaluate``, ``bin/build-db`` and ``bin/localize``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _scenes_for(workdir: str, data: str | None, scenes: str | None = None):
    from distillpose_jax.config import Config, from_dict
    from distillpose_jax.data.resolve import load_scenes

    info = json.loads((Path(workdir) / "run.json").read_text())
    cfg = from_dict(Config, info["config"])
    if scenes:
        import dataclasses

        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, scenes=tuple(scenes.split(","))))
    return (*load_scenes(cfg.data, data), cfg)


def evaluate_main(argv=None) -> None:
    from distillpose_jax.evaluate import evaluate_model, evaluate_thumbnail, run_evaluation
    from distillpose_jax.localization import load_model

    ap = argparse.ArgumentParser(prog="evaluate", description="The paper's two tables for trained models.")
    ap.add_argument("--finetune", nargs="*", default=[], metavar="WORKDIR", help="fine-tuned (or distilled) workdirs: rows 'L1 (PL+...)'")
    ap.add_argument("--pretrain", metavar="WORKDIR", help="pretrained layerwise workdir: rows 'L4..L1 (PL)' and the NN-Net baseline")
    ap.add_argument("--layer", default="4,3,2,1", help="pretrained heads to evaluate (default 4,3,2,1)")
    ap.add_argument("--no-nnnet", action="store_true", help="skip the NN-Net baseline row")
    ap.add_argument("--no-thumbnail", action="store_true", help="skip the thumbnail floor row")
    ap.add_argument("--data", help="dataset in the 7-Scenes layout (default: the one the first model was trained on)")
    ap.add_argument("--scenes", help="comma-separated subset of scenes")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--plots", help="folder for error CDFs and top-down trajectories (PNG)")
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args(argv)
    first = (args.finetune or [args.pretrain] or [None])[0]
    if first is None:
        raise SystemExit("evaluate: give --finetune WORKDIR ... and/or --pretrain WORKDIR")
    root, scenes, cfg = _scenes_for(first, args.data, args.scenes)
    from distillpose_jax.data.pipeline import ImageStore

    store = ImageStore(scenes, cfg.data.image_size)  # decoded once, shared by every row
    rows = []
    if args.pretrain:
        if not args.no_nnnet:
            rows.append(("nnnet", lambda: evaluate_model(load_model(args.pretrain, 4), scenes, "nnnet", args.batch_size,
                                                          name="NN-Net (ours)", store=store)))
        for layer in [int(x) for x in args.layer.split(",") if x]:
            rows.append((f"L{layer}", lambda layer=layer: evaluate_model(load_model(args.pretrain, layer), scenes,
                                                                        batch_size=args.batch_size, store=store)))
    for wd in args.finetune:
        rows.append((wd, lambda wd=wd: evaluate_model(load_model(wd), scenes, batch_size=args.batch_size, store=store)))
    if not args.no_thumbnail:
        rows.append(("thumb", lambda: evaluate_thumbnail(scenes, store.size, store)))
    md, _ = run_evaluation(rows, scenes, str(root), args.json, args.plots)
    print(md)
    if args.json:
        print(f"wrote {args.json}", file=sys.stderr)


def build_db_main(argv=None) -> None:
    from distillpose_jax.localization import build_database, load_model

    ap = argparse.ArgumentParser(prog="build-db", description="Encode a scene's frames into a localization database.")
    ap.add_argument("--workdir", required=True, help="trained model (finetune, distilled or pretrain workdir)")
    ap.add_argument("--scene", required=True)
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--data", help="dataset folder (default: the one the model was trained on)")
    ap.add_argument("--layer", type=int, help="layer of a pretrained model (1-4; NN-Net uses 4)")
    ap.add_argument("--out", required=True, help="database file (.npz)")
    ap.add_argument("--batch-size", type=int, default=64)
    args = ap.parse_args(argv)
    model = load_model(args.workdir, args.layer)
    _, scenes, _ = _scenes_for(args.workdir, args.data, args.scene)
    db = build_database(model, scenes[args.scene].frames(args.split), scene=args.scene, batch_size=args.batch_size)
    db.save(args.out)
    print(f"wrote {args.out}: {len(db)} frames, {db.descriptors.shape[1]}-d descriptors, model {db.fingerprint}")


def localize_main(argv=None) -> None:
    from distillpose_jax.data.sevenscenes import load_color
    from distillpose_jax.localization import Database, load_model, localize

    ap = argparse.ArgumentParser(prog="localize", description="Absolute camera poses of RGB images.")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--db", required=True, help="database built with bin/build-db by the same model")
    ap.add_argument("--layer", type=int)
    ap.add_argument("--method", default="distillpose", choices=("distillpose", "nnnet"))
    ap.add_argument("--json", help="write all poses to this JSON file")
    ap.add_argument("--pose-dir", help="write one 7-Scenes-style NAME.pose.txt (4x4 camera-to-world) per image here")
    ap.add_argument("images", nargs="+")
    args = ap.parse_args(argv)
    model = load_model(args.workdir, args.layer or (4 if args.method == "nnnet" else None))
    db = Database.load(args.db, model)
    results = []
    for path in args.images:
        p = localize(load_color(path), db, method=args.method)
        pose = p.matrix()
        results.append({"image": path, "t": p.t.tolist(), "q": p.q.tolist(), "pose": pose.tolist(),
                        "neighbour": p.name, "neighbour_index": int(p.index), "distance": float(p.distance)})
        print(f"{path}: t = {np.array2string(p.t, precision=4)}  q = {np.array2string(p.q, precision=4)}  "
              f"(neighbour {p.name}, distance {float(p.distance):.3f})")
        if args.pose_dir:
            out = Path(args.pose_dir)
            out.mkdir(parents=True, exist_ok=True)
            name = Path(path).name.replace(".color.png", "").rsplit(".", 1)[0]
            np.savetxt(out / f"{name}.pose.txt", pose, fmt="%.18e")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
