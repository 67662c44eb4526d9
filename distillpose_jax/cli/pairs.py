"""``bin/make-pairs``: NN-Net pairs or CamNet quadruplets for a dataset in the 7-Scenes layout."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from distillpose_jax.cli.common import add_config_flags, check_output_file, command, config_from_flags
from distillpose_jax.data import camnet, mining, stats
from distillpose_jax.data import pairs
from distillpose_jax.data.resolve import load_scenes


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="make-pairs", description=__doc__)
    ap.add_argument("--kind", choices=("nnnet", "camnet"), required=True)
    ap.add_argument("--out", help="output list (default: ./nnnet_pairs.txt or ./camnet_quadruplets.txt)")
    ap.add_argument("--read", help="read and check an existing list instead of generating one")
    add_config_flags(ap)  # thresholds live in the nnnet / camnet groups, e.g. --set camnet.candidates=200
    ap.add_argument("--plot", action="store_true", help="write the distribution histograms as PNG beside the list")
    args = ap.parse_args(argv)
    check_output_file(args.out, "--out")
    cfg = config_from_flags(args)
    root, scenes = load_scenes(cfg.data)
    out = Path(args.out or f"{'nnnet_pairs' if args.kind == 'nnnet' else 'camnet_quadruplets'}.txt")
    start = time.perf_counter()
    if args.kind == "nnnet":
        if args.read:
            lst = pairs.read_nnnet_pairs(args.read)
            pairs.check_pairs_against(lst, scenes, args.read)
            overlaps = stats.pair_overlaps(lst, scenes) if args.plot else None
            src = args.read
        else:
            lst = mining.make_nnnet_pairs(scenes, cfg.nnnet)
            pairs.write_nnnet_pairs(out, lst)
            overlaps, src = lst.overlap, out
            print(f"wrote {len(lst)} NN-Net pairs to {out} in {time.perf_counter() - start:.1f} s")
        columns = stats.nnnet_columns(lst, scenes, overlaps)
        title = f"NN-Net pairs distribution ({src})"
    else:
        if args.read:
            quads = pairs.read_quadruplets(args.read)
            pairs.check_quadruplets_against(quads, scenes, args.read)
            src = args.read
        else:
            quads, report = camnet.mine_camnet_quadruplets(scenes, cfg.camnet)
            pairs.write_quadruplets(out, quads)
            src = out
            print(f"wrote {len(quads)} CamNet quadruplets to {out} in {time.perf_counter() - start:.1f} s")
            for line in camnet.camnet_report(report):
                print("  " + line, file=sys.stderr)
        columns = stats.quadruplet_columns(quads, scenes)
        title = f"Quadruplets distribution ({src})"
    print(stats.summary_table(columns))
    if args.plot:
        png = Path(str(src) + ".png")
        stats.plot_distributions(columns, png, title)
        print(f"wrote {png}")


cli = command(main)
