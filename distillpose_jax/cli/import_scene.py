"""``bin/import-scene``: a capture (TUM RGB-D sequence, nerfstudio dataset, COLMAP model) -> one scene in the
7-Scenes layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from distillpose_jax.cli.common import check_output_dir, command, whole_folder
from distillpose_jax.config import ConfigError
from distillpose_jax.data.pairs import MIN_TRAIN_FRAMES
from distillpose_jax.data.importers import FORMATS, IMPORTERS


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="import-scene", description=__doc__)
    ap.add_argument("--from", dest="fmt", required=True, choices=sorted(IMPORTERS))
    ap.add_argument("src", help="TUM sequence folder, nerfstudio folder / transforms.json, or COLMAP model folder (sparse/0)")
    ap.add_argument("--out", required=True, help="ROOT/SCENE to write (then train with --data ROOT)")
    ap.add_argument("--test-every", type=int, help="every N-th frame (capture order) becomes a query (default 10, "
                    "fewer for a capture of under 30 frames so that it has queries)")
    owners: dict[str, list[str]] = {}  # each format declares its own options (data.importers.FORMAT.ARGUMENTS)
    declared = {}
    for fmt, module in FORMATS.items():
        for flag, kw in module.ARGUMENTS:
            owners.setdefault(flag, []).append(fmt)
            declared.setdefault(flag, kw)
    for flag, kw in declared.items():
        ap.add_argument(flag, **{**kw, "help": f"{' and '.join(owners[flag])}: {kw.get('help', '')}"})
    args = ap.parse_args(argv)
    for flag, kw in declared.items():
        dest = flag.lstrip("-").replace("-", "_")
        if args.fmt not in owners[flag] and getattr(args, dest) != kw.get("default"):
            raise ConfigError(f"{flag} is an option of --from {' / '.join(owners[flag])}; --from {args.fmt} does not use it")
    check_output_dir(args.out, "--out")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out}: exists and is not empty; import into a new folder")
    kw = {"test_every": args.test_every, **FORMATS[args.fmt].options(args)}
    # Built in a folder beside --out and renamed into place whole: a failed or interrupted import leaves no half
    # scene (which would load with the default camera), and a retry starts clean; an empty --out is replaced.
    with whole_folder(out, "import-scene", [args.src]) as partial:
        report = IMPORTERS[args.fmt](args.src, partial, **kw)
    skipped = f"; {len(report['skipped'])} skipped, listed below" if report["skipped"] else ""
    cams = f"; {report['cameras']} cameras" if report.get("cameras", 1) > 1 else ""
    print(f"wrote {out}: {report['frames']} frames ({report['train']} train in seq-01, {report['test']} test in "
          f"seq-02{cams}{skipped})")
    if report.get("test_every_chosen") and report["test_every"] != 10:
        print(f"note: every {ordinal(report['test_every'])} frame is a query (the default 10 would leave this capture of "
              f"{report['frames']} frames too few; --test-every sets it)")
    print(f"convention: {report['convention']}")
    for line in report["skipped"]:
        print(f"skipped {line}")
    for line in next_steps(out, report["train"]):
        print(line)


def ordinal(n: int) -> str:
    """2nd, 3rd, 5th, 11th, 21st."""
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def next_steps(out: Path, train_frames: int) -> list[str]:
    """The commands that work for this capture: the geometric database for any capture (no training), the paper's
    network where the capture has the frames to train it."""
    db = f"{out.name}.db.npz"
    lines = [f"next: bin/build-db --data {out.parent} --scene {out.name} --out {db} && bin/localize --db {db} PHOTO.jpg "
             "(no training: PnP on the capture's points)"]
    if train_frames >= MIN_TRAIN_FRAMES:
        lines.append(f"then, to train the paper's lightweight localizer: bin/reproduce --quick --data {out.parent}")
    else:
        lines.append(f"note: {train_frames} training frames are too few to train the paper's network (it needs at "
                     f"least {MIN_TRAIN_FRAMES}); the geometric database above needs none")
    return lines


cli = command(main)
