"""``bin/localize``: absolute camera poses of RGB images against a database.

``--workdir W1 --db DB1 --workdir W2 --db DB2 ...`` (pairs in order) localizes with the ensemble variant
(``inference.localize_ensemble``): the members' poses averaged; each JSON entry then lists every member's
neighbour. Every entry carries ``confidence`` in [0, 1] (``inference.confidence``; for an ensemble the members'
mean). ``--refine pnp`` (one model, a database built with ``bin/build-db --geometry``) adds ``inliers``: the PnP
inliers of the pose, 0 where the head's pose was kept (``inference.geometric``); each query is solved with its
own camera (``--intrinsics``, or its ``STEM.intrinsics.json``), and an image of another aspect is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from distillpose_jax import atomic
from distillpose_jax.cli.common import check_output_file, command
from distillpose_jax.data.sevenscenes import DatasetError, image_intrinsics, load_color, read_intrinsics_file
from distillpose_jax.inference.confidence import calibration_note
from distillpose_jax.localize_options import FLAG_NAMES, LocalizeOptions
from distillpose_jax.inference import (
    Database,
    Localizer,
    LocalizeError,
    load_model,
    localize_ensemble,
)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="localize", description="Absolute camera poses of RGB images.")
    ap.add_argument("--workdir", required=True, action="append",
                    help="trained workdir; repeat with --db for an ensemble (the n-th --db belongs to the n-th --workdir)")
    ap.add_argument("--db", required=True, action="append", help="database built with bin/build-db by the same model")
    ap.add_argument("--layer", type=int)
    ap.add_argument("--method", default="distillpose", choices=("distillpose", "nnnet"))
    ap.add_argument("--head-step", type=float, default=1.0, metavar="S",
                    help="apply fraction S in [0, 1] of the head's relative pose (0.5: the 'half step' variant, not the "
                         "paper's method; default 1)")
    ap.add_argument("--gate", type=float, metavar="C",
                    help="keep the neighbour's pose where the confidence is below C in [0, 1] (the 'gated' variant)")
    ap.add_argument("--top-k", type=int, default=1, metavar="K",
                    help="apply the head to the K nearest database frames and average the K poses (the 'top-K fusion' "
                         "variant, not the paper's method; default 1)")
    ap.add_argument("--refine", choices=["pnp"],
                    help="PnP on the database's 3-D points (a database built with bin/build-db --geometry): ORB matches "
                         "against the frames its bag of words retrieves, then against those nearest that pose; the "
                         "head's pose where under the minimum inliers; 'inliers' in the JSON")
    ap.add_argument("--intrinsics", metavar="JSON",
                    help="with --refine pnp: the queries' camera (fx, fy, cx, cy, width, height), scaled to each image; "
                         "default: an image's own STEM.intrinsics.json beside it where there is one, else the "
                         "database's colour camera")
    ap.add_argument("--json", help="write all poses to this JSON file")
    ap.add_argument("--pose-dir", help="write one 7-Scenes-style NAME.pose.txt (4x4 camera-to-world) per image here")
    ap.add_argument("images", nargs="+")
    args = ap.parse_args(argv)
    check_output_file(args.json, "--json")
    options = LocalizeOptions(args.method, args.head_step, args.gate, args.top_k, args.refine).check(FLAG_NAMES)
    if len(args.workdir) != len(args.db):
        raise LocalizeError(f"{len(args.workdir)} --workdir but {len(args.db)} --db: give one database per workdir, in the same order")
    if args.intrinsics and not args.refine:
        raise LocalizeError("--intrinsics is the queries' camera for --refine pnp; without --refine it is not used")
    given = read_intrinsics_file(args.intrinsics) if args.intrinsics else None
    if len(args.workdir) > 1 and args.refine:
        raise LocalizeError("--refine localizes with one model and its database, not an ensemble")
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
    note = calibration_note(len(dbs[0]))
    if note:
        print(note, file=sys.stderr)
    if args.refine:  # the database's own problem, said once, before any image
        if dbs[0].geometry is None:
            raise LocalizeError(f"{args.db[0]}: --refine pnp needs a database built with bin/build-db --geometry")
        if dbs[0].geometry.point_kind == "none":
            raise LocalizeError(f"{args.db[0]}: {dbs[0].geometry.report()}")
    results, failed = [], 0
    members = [Localizer(db.model, db) for db in dbs]  # set up once for every image
    for path in args.images:
        try:
            img = load_color(path)
            if len(dbs) == 1:
                cam = (given or image_intrinsics(path)) if args.refine else None
                p = members[0](img, options, refine_intrinsics=cam)
            else:
                p = localize_ensemble(img, members, head_step=options.head_step, gate=options.gate, top_k=options.top_k)
        except (DatasetError, LocalizeError) as e:  # one bad image never discards the others' poses
            failed += 1
            print(f"error: {e}", file=sys.stderr)
            results.append({"image": path, "error": str(e)})
            continue
        pose = p.matrix()
        results.append({"image": path, "t": p.t.tolist(), "q": p.q.tolist(), "pose": pose.tolist(),
                        "neighbour": p.name, "neighbour_index": np.asarray(p.index).tolist(),
                        "distance": np.asarray(p.distance, float).tolist(), "confidence": float(p.confidence)}
                       | ({} if p.inliers is None else {"inliers": int(p.inliers)}))
        where = (f"neighbour {p.name}, distance {float(p.distance):.3f}" if len(dbs) == 1 else
                 f"ensemble of {len(dbs)}, neighbours {', '.join(p.name)}") + f", confidence {float(p.confidence):.2f}"
        where += "" if p.inliers is None else f", PnP inliers {int(p.inliers)}"
        print(f"{path}: t = {np.array2string(p.t, precision=4)}  q = {np.array2string(p.q, precision=4)}  ({where})")
        if args.pose_dir:
            out = Path(args.pose_dir)
            out.mkdir(parents=True, exist_ok=True)
            atomic.savetxt(out / pose_file_name(path), pose, fmt="%.18e")
    if args.json:
        atomic.write_json(args.json, results, indent=1)
    if failed:
        raise LocalizeError(f"{failed} of {len(args.images)} images could not be localized (see above); "
                            "the others' poses were written")


def pose_file_name(image_path: str) -> str:
    """``frame-000001.color.png`` -> ``frame-000001.pose.txt`` (7-Scenes naming)."""
    name = Path(image_path).name
    for ext in (".color.png", ".color.jpg"):
        name = name.replace(ext, "")
    return name.rsplit(".", 1)[0] + ".pose.txt"


cli = command(main)
