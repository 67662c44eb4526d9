"""``bin/evaluate``: the paper's two tables for trained workdirs (rows from ``eval.rows.evaluation_rows``)."""

from __future__ import annotations

import argparse
import sys

from distillpose_jax.cli.common import check_output_dir, check_output_file, command, scenes_for
from distillpose_jax.data.pipeline import ImageStore
from distillpose_jax.eval.evaluate import run_evaluation
from distillpose_jax.eval.report import check_plot_folder
from distillpose_jax.config import ConfigError
from distillpose_jax.localize_options import FLAG_NAMES, LocalizeOptions
from distillpose_jax.pnp.solve import (BY_POINTS, RANSAC_METHODS, PnPSettings, format_guided_rounds,
                                                parse_guided_rounds)
from distillpose_jax.eval.rows import evaluation_rows, evaluation_sources


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="evaluate", description="The paper's two tables for trained models.")
    ap.add_argument("--finetune", nargs="*", default=[], metavar="WORKDIR", help="fine-tuned (or distilled) workdirs: rows 'L1 (PL+...)'")
    ap.add_argument("--ensemble", nargs="+", action="append", default=[], metavar="WORKDIR",
                    help="a row for the ensemble variant: these workdirs localize together, their poses averaged "
                         "(repeat the flag for several ensembles)")
    ap.add_argument("--pretrain", metavar="WORKDIR", help="pretrained layerwise workdir: rows 'L4..L1 (PL)' and the NN-Net baseline")
    ap.add_argument("--layer", default="4,3,2,1", help="pretrained heads to evaluate (default 4,3,2,1)")
    ap.add_argument("--no-nnnet", action="store_true", help="skip the NN-Net baseline row")
    ap.add_argument("--no-thumbnail", action="store_true", help="skip the thumbnail floor row")
    ap.add_argument("--data", help="dataset in the 7-Scenes layout (default: the one the first model was trained on)")
    ap.add_argument("--scenes", help="comma-separated subset of scenes")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--plots", help="folder for error CDFs and top-down trajectories (PNG)")
    ap.add_argument("--tensorboard", metavar="DIR", help="also write the figures (and the plots, with --plots) as TensorBoard events here")
    ap.add_argument("--head-step", type=float, metavar="S",
                    help="extra row per --finetune workdir: '<row>, half step' (S = 0.5) applies fraction S of the head's "
                         "relative pose (not the paper's method)")
    ap.add_argument("--gate", type=float, metavar="C",
                    help="extra row per --finetune workdir: '<row>, gated' keeps the neighbour's pose where the "
                         "confidence is below C (not the paper's method)")
    ap.add_argument("--top-k", type=int, metavar="K",
                    help="extra row per --finetune workdir: '<row>, top-K fusion' applies the head to the K nearest "
                         "database frames and averages the K poses (not the paper's method)")
    ap.add_argument("--refine", choices=["pnp"],
                    help="extra row per --finetune workdir: '<row>, PnP on database depth' (or 'on triangulated points' "
                         "where the frames have no depth): ORB matches against the frames a bag of words retrieves, "
                         "PnP, again against the frames nearest that pose; the head's pose where under the minimum "
                         "inliers (a change of method, not the paper's)")
    default = PnPSettings()
    ap.add_argument("--pnp-retrieval", choices=["bow", "descriptor"], default=default.retrieval,
                    help=f"the PnP row's retrieval: the database's bag of words, or the model's nearest (default {default.retrieval})")
    def by_points(name: str) -> str:
        return "default by the database's points: " + ", ".join(f"{v[name]} with {kind}" for kind, v in BY_POINTS.items())
    ap.add_argument("--pnp-candidates", type=int, default=default.candidates, metavar="K",
                    help=f"database frames matched at once ({by_points('candidates')})")
    ap.add_argument("--pnp-one-pass", action="store_true", help="no second pass against the frames nearest the first pose")
    ap.add_argument("--pnp-second-candidates", type=int, default=default.second_candidates, metavar="K",
                    help=f"the frames nearest the first pose the second pass matches ({by_points('second_candidates')})")
    ap.add_argument("--pnp-min-inliers", type=int, default=default.min_inliers, metavar="N",
                    help=f"under N inliers the head's pose is kept ({by_points('min_inliers')})")
    ap.add_argument("--pnp-query-features", type=int, default=default.query_features, metavar="N",
                    help=f"the query's ORB keypoints (default {default.query_features}; 1000 is faster and less accurate)")
    ap.add_argument("--pnp-min-angle", type=int, default=default.min_angle_deg, metavar="DEG",
                    help=f"each solve starts with the triangulated points whose rays meet at DEG or wider, all only "
                         f"where those give too few inliers (default {default.min_angle_deg}; 0: all at once)")
    ap.add_argument("--pnp-correction-frames", type=int, default=default.correction_frames, metavar="K",
                    help=f"a pose solved on adjusted, triangulated points is moved to the given poses' frame by its K "
                         f"nearest database frames (default {default.correction_frames}; 0: not moved)")
    ap.add_argument("--pnp-guided-rounds", default=format_guided_rounds(default.guided_rounds), metavar="R:B,...",
                    help="after the last solve, each round matches the points by projection within R px (at 640 px "
                         "wide) and B Hamming bits and refines the pose on them (default "
                         f"{format_guided_rounds(default.guided_rounds)}; none: not done)")
    ap.add_argument("--pnp-guided-frames", type=int, default=default.guided_frames, metavar="K",
                    help=f"the matches by projection use the K database frames nearest the solved pose (default "
                         f"{default.guided_frames})")
    ap.add_argument("--pnp-ransac", choices=RANSAC_METHODS, default=default.ransac,
                    help=f"PnP's RANSAC: OpenCV's USAC or its classic loop (default {default.ransac})")
    ap.add_argument("--pnp-ransac-seed", type=int, default=None, metavar="S",
                    help="shuffle the matches by S before RANSAC: another draw of the same solve (default: their order)")
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args(argv)
    check_output_file(args.json, "--json")
    for flag, folder in (("--plots", args.plots), ("--tensorboard", args.tensorboard)):
        check_output_dir(folder, flag)
    if args.plots:
        check_plot_folder(args.plots)  # a folder of the user's is refused before any evaluation
    try:
        layers = [int(x) for x in args.layer.split(",") if x.strip()]
    except ValueError:
        layers = []
    if not layers or any(not 1 <= x <= 4 for x in layers):
        raise ConfigError(f"--layer must be comma-separated heads among 1, 2, 3, 4, got {args.layer!r}")
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    named = args.finetune + ([args.pretrain] if args.pretrain else []) + [wd for group in args.ensemble for wd in group]
    first = named[0] if named else None
    if first is None:
        raise ConfigError("nothing to evaluate: give --finetune WORKDIR ..., --pretrain WORKDIR and/or --ensemble WORKDIR ...")
    root, scenes, cfg = scenes_for(first, args.data, args.scenes)

    LocalizeOptions(head_step=1.0 if args.head_step is None else args.head_step, gate=args.gate,  # each extra row's
                    top_k=1 if args.top_k is None else args.top_k).check(FLAG_NAMES)
    pnp = PnPSettings(args.pnp_retrieval, args.pnp_candidates, not args.pnp_one_pass, args.pnp_min_inliers,
                      args.pnp_query_features, args.pnp_min_angle, args.pnp_second_candidates, args.pnp_ransac_seed,
                      args.pnp_correction_frames, parse_guided_rounds(args.pnp_guided_rounds),
                      args.pnp_guided_frames, args.pnp_ransac).check()
    extras = [opts for opts, v in ((LocalizeOptions(head_step=args.head_step), args.head_step),
                                   (LocalizeOptions(gate=args.gate), args.gate), (LocalizeOptions(top_k=args.top_k), args.top_k),
                                   (LocalizeOptions(refine=args.refine, pnp=pnp if pnp != default else None), args.refine))
              if v is not None]
    store = ImageStore(scenes, cfg.data.image_size)  # decoded once, shared by every row
    rows = evaluation_rows(scenes, store, pretrain=args.pretrain, layers=layers,
                           nnnet=not args.no_nnnet, finetune=[(wd, opts) for wd in args.finetune for opts in [LocalizeOptions()] + extras],
                           ensembles=args.ensemble, thumbnail=not args.no_thumbnail, batch_size=args.batch_size)
    sources = evaluation_sources(scenes, rows, named) if args.json else None
    md, _ = run_evaluation(rows, scenes, str(root), args.json, args.plots, args.tensorboard, sources)
    print(md)
    if args.json:
        print(f"wrote {args.json}", file=sys.stderr)


cli = command(main)
