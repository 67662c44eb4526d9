"""``bin/localize``: absolute camera poses of RGB images against a database.

``--workdir W1 --db DB1 --workdir W2 --db DB2 ...`` (pairs in order) localizes with the ensemble variant
(``inference.localize_ensemble``): the members' poses averaged; each JSON entry then lists every member's
neighbour.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from distillpose_jax.cli.common import check_output_file, command
from distillpose_jax.data.sevenscenes import DatasetError, load_color
from distillpose_jax.inference import Database, LocalizeError, load_model, localize, localize_ensemble


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="localize", description="Absolute camera poses of RGB images.")
    ap.add_argument("--workdir", required=True, action="append",
                    help="trained workdir; repeat with --db for an ensemble (the n-th --db belongs to the n-th --workdir)")
    ap.add_argument("--db", required=True, action="append", help="database built with bin/build-db by the same model")
    ap.add_argument("--layer", type=int)
    ap.add_argument("--method", default="distillpose", choices=("distillpose", "nnnet"))
    ap.add_argument("--json", help="write all poses to this JSON file")
    ap.add_argument("--pose-dir", help="write one 7-Scenes-style NAME.pose.txt (4x4 camera-to-world) per image here")
    ap.add_argument("images", nargs="+")
    args = ap.parse_args(argv)
    check_output_file(args.json, "--json")
    if len(args.workdir) != len(args.db):
        raise LocalizeError(f"{len(args.workdir)} --workdir but {len(args.db)} --db: give one database per workdir, in the same order")
    if len(args.workdir) > 1 and args.method != "distillpose":
        raise LocalizeError(f"an ensemble (several --workdir) localizes with --method distillpose, not {args.method}")
    pose_names = {}
    if args.pose_dir:
        if Path(args.pose_dir).exists() and not Path(args.pose_dir).is_dir():
            raise LocalizeError(f"{args.pose_dir}: --pose-dir must be a folder")
        for path in args.images:
            name = pose_file_name(path)
            if name in pose_names and pose_names[name] != path:
                raise LocalizeError(f"{pose_names[name]} and {path} would both write {name} in --pose-dir; "
                                    "localize them in separate runs (or with separate --pose-dir)")
            pose_names[name] = path
    layer = args.layer or (4 if args.method == "nnnet" else None)
    dbs = [Database.load(d, load_model(w, layer)) for w, d in zip(args.workdir, args.db)]
    results, failed = [], 0
    for path in args.images:
        try:
            img = load_color(path)
            p = localize(img, dbs[0], method=args.method) if len(dbs) == 1 else localize_ensemble(img, dbs)
        except (DatasetError, LocalizeError) as e:  # one bad image never discards the others' poses
            failed += 1
            print(f"error: {e}", file=sys.stderr)
            results.append({"image": path, "error": str(e)})
            continue
        pose = p.matrix()
        results.append({"image": path, "t": p.t.tolist(), "q": p.q.tolist(), "pose": pose.tolist(),
                        "neighbour": p.name, "neighbour_index": np.asarray(p.index).tolist(),
                        "distance": np.asarray(p.distance, float).tolist()})
        where = (f"neighbour {p.name}, distance {float(p.distance):.3f}" if len(dbs) == 1 else
                 f"ensemble of {len(dbs)}, neighbours {', '.join(p.name)}")
        print(f"{path}: t = {np.array2string(p.t, precision=4)}  q = {np.array2string(p.q, precision=4)}  ({where})")
        if args.pose_dir:
            out = Path(args.pose_dir)
            out.mkdir(parents=True, exist_ok=True)
            np.savetxt(out / pose_file_name(path), pose, fmt="%.18e")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    if failed:
        raise LocalizeError(f"{failed} of {len(args.images)} images could not be localized (see above); "
                            "the others' poses were written")


def pose_file_name(image_path: str) -> str:
    """``frame-000001.color.png`` -> ``frame-000001.pose.txt`` (7-Scenes naming)."""
    return Path(image_path).name.replace(".color.png", "").rsplit(".", 1)[0] + ".pose.txt"


cli = command(main)
