"""``bin/localize``: absolute camera poses of RGB images against a database."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from distillpose_jax.cli.common import command
from distillpose_jax.data.sevenscenes import load_color
from distillpose_jax.inference import Database, load_model, localize


def main(argv=None) -> None:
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


cli = command(main)
