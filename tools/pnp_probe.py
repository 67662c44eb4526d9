"""Geometry after retrieval: local features + PnP against the retrieved neighbours' depth (a probe, an extra row).

    python tools/pnp_probe.py --finetune out/fold-a-s0/finetune-PL+PA+H --data /tmp/folds/a \
        --settings "orb,525,1,15;sift,525,3,30"

A change of method, not the paper's: for each query, the trained model's k nearest database frames (L1, the
paper's retrieval), OpenCV features matched between the query's colour image and each neighbour's (ratio test
0.8), each matched neighbour keypoint lifted to 3-D with the neighbour's depth and pose,
``X = R_db d K^-1 x + t_db`` (the frustum-overlap back-projection), then ``cv2.solvePnPRansac`` (reprojection
error 8 px, 1,000 iterations) for the query's camera. The neighbour with the most inliers wins; with fewer than
``min_inliers`` inliers the pose is the shipped head's (L1 (PL+PA+H) on the nearest neighbour): the row falls
back to the head where geometry has nothing to say. Lifting and PnP are the library's (``inference.geometric``);
the features and the query's focal are this probe's settings.

A setting is ``feature,focal,k,min_inliers``: ``feature`` orb (2,000 keypoints) or sift (2,000); ``focal`` the
colour camera's focal length in pixels at 640x480 (7-Scenes ships only the depth camera's, 585; 525 is the
colour camera's usual value), used for the query's projection; the neighbour's keypoints are lifted with the
depth camera's intrinsics (7-Scenes depth and colour are not registered; the depth pixel under the colour
keypoint is taken, as in most uses of the dataset). Prints, per setting, the medians and the fractions within
10 cm / 10 deg and 25 cm / 10 deg of: the neighbour, the shipped head, the PnP row, and how often PnP was used;
``--json`` also records how the inlier count ranks the row's translation errors (Spearman of minus the inliers
against the error, and the medians of the 80 % of queries with most inliers) (docs/results.md, "Geometry after
retrieval").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import scipy.stats

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax import atomic  # noqa: E402
from distillpose_jax.cli.common import scenes_for  # noqa: E402
from distillpose_jax.geometry import compose_pose  # noqa: E402
from distillpose_jax.data.images import network_images  # noqa: E402
from distillpose_jax.data.pipeline import ImageStore  # noqa: E402
from distillpose_jax.data.sevenscenes import load_color, load_depth  # noqa: E402
from distillpose_jax.eval.evaluate import thumbnail  # noqa: E402
from distillpose_jax.inference import geometric, load_model, preprocess  # noqa: E402
from tools.neighbour_probe import medians, nearest  # noqa: E402


def parse_setting(s: str) -> dict:
    feature, focal, k, n = s.split(",")
    if feature not in ("orb", "sift"):
        raise SystemExit(f"--settings: feature must be orb or sift, got {feature!r}")
    return {"feature": feature, "focal": float(focal), "k": int(k), "min_inliers": int(n), "label": s}


class Features:
    """Keypoints and descriptors of every frame, computed once per feature kind (grey 640x480)."""

    def __init__(self, kind: str):
        self.kind = kind
        self.det = cv2.ORB_create(2000) if kind == "orb" else cv2.SIFT_create(2000)
        norm = cv2.NORM_HAMMING if kind == "orb" else cv2.NORM_L2
        self.matcher = cv2.BFMatcher(norm)
        self.cache: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}

    def of(self, path: str):
        if path not in self.cache:
            grey = cv2.cvtColor(load_color(path), cv2.COLOR_RGB2GRAY)
            kps, desc = self.det.detectAndCompute(grey, None)
            self.cache[path] = (np.array([k.pt for k in kps], np.float32).reshape(-1, 2), desc)
        return self.cache[path]

    def match(self, a, b) -> np.ndarray:
        """(M, 2) index pairs passing Lowe's ratio test 0.8."""
        if a is None or b is None or len(a) < 2 or len(b) < 2:
            return np.zeros((0, 2), int)
        out = [(m.queryIdx, m.trainIdx) for m, n in (p for p in self.matcher.knnMatch(a, b, k=2) if len(p) == 2)
               if m.distance < 0.8 * n.distance]
        return np.array(out, int).reshape(-1, 2)


def pnp(feat: Features, query, neighbour, focal: float, intrinsics, depth_cache: dict):
    """(inliers, t, q) of the query's camera-to-world pose from PnP on one neighbour, or (0, None, None): the
    library's lifting and PnP (``inference.geometric``) on this probe's features and query focal."""
    kq, dq = feat.of(query.color_path)
    kd, dd = feat.of(neighbour.color_path)
    m = feat.match(dq, dd)
    if len(m) < 6 or neighbour.depth_path is None:
        return 0, None, None
    if neighbour.depth_path not in depth_cache:
        depth_cache[neighbour.depth_path] = load_depth(neighbour.depth_path)
    ok, world = geometric.lift(kd[m[:, 1]], depth_cache[neighbour.depth_path], intrinsics, neighbour.pose)
    cam = np.array([[focal, 0, 320.0], [0, focal, 240.0], [0, 0, 1]])
    return geometric.pose_from_points(world, kq[m[ok, 0]], cam)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--finetune", required=True, help="a fine-tuned (distilled) workdir")
    ap.add_argument("--data", help="its dataset (default: the one it was trained on)")
    ap.add_argument("--settings", default="orb,525,1,15", help="';'-separated feature,focal,k,min_inliers")
    ap.add_argument("--json", help="append one JSON line per scene and setting here")
    args = ap.parse_args(argv)
    settings = [parse_setting(s) for s in args.settings.split(";")]
    model = load_model(args.finetune)
    _, scenes, _ = scenes_for(args.finetune, args.data)
    for name, sc in scenes.items():
        store = ImageStore({name: sc}, model.image_size, progress=False)
        im_db, im_q = (network_images(f, model.image_size, store) for f in (sc.train, sc.test))
        f_db, f_q = (np.asarray(model.embed(preprocess(x, model.image_size))) for x in (im_db, im_q))
        t_db, q_db = np.stack([f.t for f in sc.train]), np.stack([f.q for f in sc.train])
        t_true, q_true = np.stack([f.t for f in sc.test]), np.stack([f.q for f in sc.test])
        idx = nearest(f_db, f_q, max(s["k"] for s in settings))
        t_rel, q_rel = model.relative(jnp.asarray(f_db[idx[:, 0]]), jnp.asarray(f_q))
        t_head, q_head = (np.asarray(a) for a in compose_pose(
            t_db[idx[:, 0]], q_db[idx[:, 0]], t_rel, q_rel, frame=model.frame))
        th_db, th_q = thumbnail(im_db), thumbnail(im_q)
        th = np.argmax(th_q @ th_db.T, 1)
        truth = (t_true, q_true)
        base = {"neighbour": medians(t_db[idx[:, 0]], q_db[idx[:, 0]], *truth), "head": medians(t_head, q_head, *truth),
                "thumbnail": medians(t_db[th], q_db[th], *truth)}
        feats: dict[str, Features] = {}
        depth_cache: dict = {}
        for s in settings:
            start = time.time()
            feat = feats.setdefault(s["feature"], Features(s["feature"]))
            t_out, q_out, n_inl = t_head.copy(), q_head.copy(), np.zeros(len(sc.test), int)
            for i, query in enumerate(sc.test):
                best = (0, None, None)
                for j in idx[i, : s["k"]]:
                    cand = pnp(feat, query, sc.train[j], s["focal"], sc.intrinsics, depth_cache)
                    if cand[0] > best[0]:
                        best = cand
                n_inl[i] = best[0]
                if best[0] >= s["min_inliers"]:
                    t_out[i], q_out[i] = best[1], best[2]
            err = np.linalg.norm(t_out - t_true, axis=1)
            top = np.argsort(-n_inl, kind="stable")[: int(round(0.8 * len(n_inl)))]  # the 80 % with most inliers
            row = dict(base, scene=name, setting=s["label"], pnp=medians(t_out, q_out, *truth),
                       used=float(np.mean(n_inl >= s["min_inliers"])), median_inliers=float(np.median(n_inl)),
                       spearman_inliers=float(scipy.stats.spearmanr(-n_inl, err)[0]),
                       pnp_80_most_inliers=medians(t_out[top], q_out[top], t_true[top], q_true[top]),
                       seconds=round(time.time() - start, 1))
            fmt = lambda m: f"{m['t']:.3f} m, {m['r']:.2f} deg, {100 * m['f10']:.0f} / {100 * m['f25']:.0f} %"  # noqa: E731
            print(f"{name} | {s['label']} | neighbour {fmt(row['neighbour'])} | head {fmt(row['head'])} | "
                  f"pnp {fmt(row['pnp'])} | used {100 * row['used']:.0f} % | thumbnail {fmt(row['thumbnail'])} | "
                  f"{row['seconds']} s", flush=True)
            if args.json:  # one line appended per row, the file replaced whole (atomic.write_text)
                before = Path(args.json).read_text() if Path(args.json).is_file() else ""
                atomic.write_text(args.json, before + json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
