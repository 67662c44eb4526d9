"""``bin/import-scene``: a capture (TUM RGB-D sequence, nerfstudio dataset, COLMAP model) -> one scene in the
7-Scenes layout."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from distillpose_jax.cli.common import command, whole_folder
from distillpose_jax.config import ConfigError
from distillpose_jax.data.importers import IMPORTERS, TUM_DEFAULT_INTRINSICS


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="import-scene", description=__doc__)
    ap.add_argument("--from", dest="fmt", required=True, choices=sorted(IMPORTERS))
    ap.add_argument("src", help="TUM sequence folder, nerfstudio folder / transforms.json, or COLMAP model folder (sparse/0)")
    ap.add_argument("--out", required=True, help="ROOT/SCENE to write (then train with --data ROOT)")
    ap.add_argument("--test-every", type=int, help="every N-th frame (capture order) becomes a query (default 10, "
                    "fewer for a capture of under 30 frames so that it has queries)")
    ap.add_argument("--max-difference", type=float, default=0.02, help="TUM: timestamp tolerance in seconds")
    ap.add_argument("--intrinsics", help="TUM: fx,fy,cx,cy (default: the benchmark's 525,525,319.5,239.5)")
    ap.add_argument("--images", help="COLMAP: the image folder (default: MODEL/../images where it exists, as beside an "
                    "undistorted dense/sparse, else MODEL/../../images)")
    ap.add_argument("--scale", type=float,
                    help="COLMAP and nerfstudio: metres per unit of the capture's translations (default: unknown, "
                         "and errors are reported in the capture's own units)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder; --out names the scene folder to write")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out}: exists and is not empty; import into a new folder")
    kw = {"test_every": args.test_every}
    if args.fmt == "tum":
        kw["max_difference"] = args.max_difference
        if args.intrinsics:
            try:
                vals = tuple(float(v) for v in args.intrinsics.split(","))
            except ValueError:
                vals = ()
            if len(vals) != 4:
                raise ConfigError(f"--intrinsics expects fx,fy,cx,cy, got {args.intrinsics!r}")
            if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
                raise ConfigError(f"--intrinsics: fx and fy must be positive and every value finite, got {args.intrinsics!r}")
            kw["intrinsics"] = vals
        else:
            kw["intrinsics"] = TUM_DEFAULT_INTRINSICS
    if args.fmt == "colmap":
        kw.update(images=args.images, scale=args.scale)
    if args.fmt == "nerfstudio":
        kw.update(scale=args.scale)
    # Built in a folder beside --out and renamed into place whole: a failed or interrupted import leaves no half
    # scene (which would load with the default camera), and a retry starts clean; an empty --out is replaced.
    with whole_folder(out) as partial:
        report = IMPORTERS[args.fmt](args.src, partial, **kw)
    skipped = f"; {len(report['skipped'])} skipped, listed below" if report["skipped"] else ""
    cams = f"; {report['cameras']} cameras" if report.get("cameras", 1) > 1 else ""
    print(f"wrote {out}: {report['frames']} frames ({report['train']} train in seq-01, {report['test']} test in "
          f"seq-02{cams}{skipped})")
    if report.get("test_every_chosen") and report["test_every"] != 10:
        print(f"note: every {report['test_every']}th frame is a query (the default 10 would leave this capture of "
              f"{report['frames']} frames too few; --test-every sets it)")
    print(f"convention: {report['convention']}")
    for line in report["skipped"]:
        print(f"skipped {line}")
    print(f"next: bin/reproduce --quick --data {out.parent}")


cli = command(main)
