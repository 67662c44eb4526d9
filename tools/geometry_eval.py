"""The geometric path alone on a scene, beside its baselines: what docs/results.md's "The accurate path" rows come from.

    python tools/geometry_eval.py --data /tmp/folds/b-gap --json b-gap.json                  # the shipped settings
    python tools/geometry_eval.py --data /tmp/folds/b-gap --retrieval truth                   # the ceiling
    python tools/geometry_eval.py --data /tmp/folds/b-gap --retrieval thumbnail --one-pass    # the old candidates
    python tools/geometry_eval.py --data /tmp/folds/a-gap --ransac-draws 1,2,3,4              # and 4 more draws
    python tools/geometry_eval.py --data /tmp/folds/a-gap --guided-rounds none                # no matches by projection

Database: the scene's training frames, built as ``bin/build-db --geometry`` builds them (depth where a frame has
it, triangulated points where not; ``pnp.solve.build_geometry``); queries: its test frames at full
resolution, localized by ``pnp.solve.refine``. No trained model: where PnP finds fewer than the minimum
inliers the pose is the thumbnail's nearest frame's (the floor every row must beat), so the figures are the
geometric path's own. ``--retrieval``: ``bow`` (the database's bag of words, the shipped default), ``thumbnail``
(a 32x24 thumbnail's nearest frames as the candidates) or ``truth`` (the frames nearest the query's true pose: a
ceiling for any retrieval, not a result). Prints the medians and the shares within 5 cm / 5 deg, 10 cm / 10 deg and
25 cm / 10 deg of PnP, the thumbnail and the ground-truth-nearest frame, how often PnP was used, its time per query
and the build's per frame, the recall at 1 / 3 / 10 of a usable frame (one within 0.5 m and 30 deg of the
query) by the bag of words and by the thumbnail, and the median error as a share of the camera-to-subject distance
(``data.viewing``: the scale a capture of unknown units can be judged by). ``--ransac-draws``: the same queries
solved again with RANSAC's draw changed (``PnPSettings.ransac_seed``): a fold's share within 10 cm / 10 deg moves
by several points between draws (docs/history.md, "RANSAC's draw"), so a setting is judged by the mean of draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax.infra import atomic  # noqa: E402
from distillpose_jax.data.sevenscenes import list_scenes, load_color, load_scene  # noqa: E402
from distillpose_jax.data.viewing import subject_distance  # noqa: E402
from distillpose_jax.eval.evaluate import thumbnail  # noqa: E402
from distillpose_jax.pnp import settings as pnp_settings  # noqa: E402
from distillpose_jax.pnp import solve  # noqa: E402
from distillpose_jax.poses import pose_errors  # noqa: E402
from tools.bench_scale import usable_frames  # noqa: E402


def summary(e_t, e_r) -> dict:
    return {"t_median": float(np.median(e_t)), "r_median_deg": float(np.median(e_r)),
            "within_5cm_5deg": float(np.mean((e_t < 0.05) & (e_r < 5))),
            "within_10cm_10deg": float(np.mean((e_t < 0.10) & (e_r < 10))),
            "within_25cm_10deg": float(np.mean((e_t < 0.25) & (e_r < 10)))}


def evaluate_scene(scene, retrieval: str, settings: solve.PnPSettings, draws=(None,)) -> dict:
    """The figures of one scene; ``draws``: the RANSAC draws (``PnPSettings.ransac_seed``) to run on the one
    database, the first giving the headline figures and each its own entry in ``draws``."""
    db, queries = scene.train, scene.test
    db_t, db_q = np.stack([f.t for f in db]), np.stack([f.q for f in db])
    t_true, q_true = np.stack([f.t for f in queries]), np.stack([f.q for f in queries])
    start = time.perf_counter()
    geo = solve.build_geometry(db, scene.color_camera, scene.intrinsics, use_depth=not scene.sparse_depth)
    build_s = time.perf_counter() - start
    print(geo.report(), file=sys.stderr)
    images = [load_color(f.color_path) for f in queries]
    th_db = thumbnail([load_color(f.color_path) for f in db])
    th_q = thumbnail(images)
    by_thumb = np.argsort(-(th_q @ th_db.T), axis=1, kind="stable")
    truth = np.stack([solve.nearest_by_pose(t, q, db_t, db_q, len(db)) for t, q in zip(t_true, q_true)])
    cand = {"bow": None, "thumbnail": by_thumb, "truth": truth}[retrieval]
    if retrieval != "bow":
        settings = dataclasses.replace(settings, retrieval="descriptor")
    settings = settings.for_points(geo.point_kind)  # what refine uses, recorded with the figures
    fallback_t, fallback_q = db_t[by_thumb[:, 0]], db_q[by_thumb[:, 0]]
    runs = []
    for seed in draws:
        start = time.perf_counter()
        t, q, inliers = solve.refine(images, fallback_t, fallback_q, geo, db_t, db_q, cand,
                                         [f.intrinsics for f in queries], dataclasses.replace(settings, ransac_seed=seed))
        runs.append({"ransac_seed": seed, "pnp": summary(*pose_errors(t, q, t_true, q_true)),
                     "pnp_used": float(np.mean(inliers >= settings.min_inliers)),
                     "query_ms": (time.perf_counter() - start) / len(queries) * 1e3, "t": t, "q": q})
    usable = lambda order: np.array([usable_frames(db_t[o], db_q[o], tt, qq)  # noqa: E731
                                     for o, tt, qq in zip(order, t_true, q_true)])
    bow_scores = [geo.bow.scores(geo.vocabulary.words(d if d is not None else np.zeros((0, 32), np.uint8)))
                  for d in (solve.keypoints(im, settings.query_features)[1] for im in images)]
    by_bow = np.stack([solve.ranked_by_bow(s, 10, db_t, db_q, settings.group_frames) for s in bow_scores])
    by_score = np.stack([solve.smallest(-s, 10) for s in bow_scores])
    recall = {name: {k: float(usable(order[:, :k]).any(1).mean()) for k in (1, 3, 10)}
              for name, order in (("bow", by_bow), ("bow_by_score", by_score), ("thumbnail", by_thumb[:, :10]))}
    scale = subject_distance(np.stack([f.pose for f in db]))
    e_t = pose_errors(runs[0]["t"], runs[0]["q"], t_true, q_true)[0]
    return {"scene": scene.name, "units": scene.units, "subject_distance": scale,
            "pnp_t_median_over_subject_distance": float(np.median(e_t) / scale) if scale else None, "database_frames": len(db), "queries": len(queries),
            "points": geo.point_kind, "retrieval": retrieval, "settings": dataclasses.asdict(settings),
            "pnp": runs[0]["pnp"], "pnp_used": runs[0]["pnp_used"],
            "draws": [{k: v for k, v in r.items() if k not in ("t", "q")} for r in runs],
            "thumbnail": summary(*pose_errors(fallback_t, fallback_q, t_true, q_true)),
            "truth_nearest": summary(*pose_errors(db_t[truth[:, 0]], db_q[truth[:, 0]], t_true, q_true)),
            "usable_frame_recall": recall, "query_ms": float(np.mean([r["query_ms"] for r in runs])),
            "build_ms_per_frame": build_s / len(db) * 1e3}


def fmt(s: dict, units: str) -> str:
    return (f"{s['t_median']:.3f} {units}, {s['r_median_deg']:.2f} deg; {100 * s['within_5cm_5deg']:.0f} / "
            f"{100 * s['within_10cm_10deg']:.0f} / {100 * s['within_25cm_10deg']:.0f} %")


def scale_note(r: dict, units: str) -> str:
    """The camera-to-subject distance and PnP's median error as a share of it, or why there is none."""
    if r["subject_distance"] is None:
        return "camera-to-subject distance unknown (no two optical axes meet)"
    return (f"camera-to-subject {r['subject_distance']:.3f} {units}, PnP's median error "
            f"{100 * r['pnp_t_median_over_subject_distance']:.1f} % of it")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a dataset root in the 7-Scenes layout")
    ap.add_argument("--scene", help="default: every scene under --data")
    ap.add_argument("--retrieval", choices=["bow", "thumbnail", "truth"], default="bow")
    own = ("retrieval", "ransac_seed")  # this tool's --retrieval and --ransac-draws take their place
    pnp_settings.add_flags(ap, prefix="--", exclude=own)  # --candidates K, ...
    ap.add_argument("--ransac-draws", default="", metavar="S,S,...",
                    help="also run these RANSAC draws (PnPSettings.ransac_seed) on the same database after the "
                         "matches' own order, and print each one's share within 10 cm / 10 deg")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    settings = pnp_settings.from_flags(args, prefix="--", exclude=own)
    try:
        draws = (None, *(int(x) for x in args.ransac_draws.split(",") if x.strip()))
    except ValueError:
        ap.error(f"--ransac-draws: comma-separated integers, got {args.ransac_draws!r}")
    for seed in draws:
        dataclasses.replace(settings, ransac_seed=seed).check()
    results = []
    for name in [args.scene] if args.scene else list_scenes(args.data):
        r = evaluate_scene(load_scene(args.data, name), args.retrieval, settings, draws)
        u = "m" if r["units"] == "m" else "units"
        print(f"{args.data} {name} ({r['points']}, {args.retrieval} retrieval): PnP {fmt(r['pnp'], u)} "
              f"(used {100 * r['pnp_used']:.0f} %); thumbnail {fmt(r['thumbnail'], u)}; truth-nearest frame "
              f"{fmt(r['truth_nearest'], u)}; usable frame in bow top 1/3/10 "
              f"{'/'.join(f'{100 * v:.0f}' for v in r['usable_frame_recall']['bow'].values())} %, thumbnail "
              f"{'/'.join(f'{100 * v:.0f}' for v in r['usable_frame_recall']['thumbnail'].values())} %; "
              f"{r['query_ms']:.1f} ms a query, build {r['build_ms_per_frame']:.0f} ms a frame; {scale_note(r, u)}")
        if len(draws) > 1:
            share = [100 * d["pnp"]["within_10cm_10deg"] for d in r["draws"]]
            print(f"{args.data} {name}: within 10 cm / 10 deg by RANSAC draw (the matches' order, then "
                  f"{', '.join(map(str, draws[1:]))}): {' / '.join(f'{v:.0f}' for v in share)} %; mean "
                  f"{np.mean(share):.1f} %, {min(share):.0f}-{max(share):.0f} %")
        results.append(r)
    if args.json:
        atomic.write_json(args.json, results, indent=1)


if __name__ == "__main__":
    main()
