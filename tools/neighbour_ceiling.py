"""What any neighbour-only answer can reach on a split: the thumbnail baseline against the database's best frames.

    python tools/neighbour_ceiling.py /tmp/folds/a /tmp/folds/b /tmp/folds/c /tmp/folds/d

Per scene (ground-truth poses only, no model): the thumbnail's median errors and fractions within 10 cm / 10 deg
and 25 cm / 10 deg; the fraction of queries that have *any* database frame within those thresholds (a perfect
retrieval's fractions); the fraction with a database frame inside both of the thumbnail's medians; and the
medians of the frame that minimises max(t / t_thumb, r / r_thumb), the neighbour best placed to beat the thumbnail
on both medians. Where a perfect retrieval's fraction equals the thumbnail's, only a head that corrects beyond the
database can beat the thumbnail there (docs/results.md, "A ceiling for neighbours").
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from distillpose_jax.data import load_dataset  # noqa: E402
from distillpose_jax.eval.evaluate import evaluate_thumbnail  # noqa: E402

THRESHOLDS = ((0.10, 10.0), (0.25, 10.0))


def pairwise_errors(t_q, q_q, t_db, q_db):
    """(Q, D) translation (m) and rotation (deg) errors of every database pose as the answer to every query."""
    e_t = np.linalg.norm(t_q[:, None] - t_db[None], axis=-1)
    e_r = np.degrees(2 * np.arccos(np.clip(np.abs(q_q @ q_db.T), 0.0, 1.0)))
    return e_t, e_r


def fractions(ok_t, ok_r):
    return " / ".join(f"{100 * np.mean(a & b):.0f}" for a, b in zip(ok_t, ok_r)) + " %"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="+", help="dataset folders (7-Scenes layout)")
    args = ap.parse_args(argv)
    print("| data | scene | thumbnail | thumbnail within 10 cm / 10°, 25 cm / 10° | any database frame within them "
          "| queries with a frame inside both thumbnail medians | best-placed frame's medians |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for root in args.data:
        scenes = load_dataset(root)
        thumb = evaluate_thumbnail(scenes)
        for name, sc in scenes.items():
            if not sc.test:
                continue
            t_q, q_q = np.stack([f.t for f in sc.test]), np.stack([f.q for f in sc.test])
            t_db, q_db = np.stack([f.t for f in sc.train]), np.stack([f.q for f in sc.train])
            e_t, e_r = pairwise_errors(t_q, q_q, t_db, q_db)
            raw = thumb.raw[name]
            tt, tr = float(np.median(raw["e_t"])), float(np.median(raw["e_r"]))
            thumb_frac = fractions([raw["e_t"] <= a for a, _ in THRESHOLDS], [raw["e_r"] <= b for _, b in THRESHOLDS])
            any_frac = " / ".join(f"{100 * np.mean(((e_t <= a) & (e_r <= b)).any(1)):.0f}" for a, b in THRESHOLDS) + " %"
            inside = 100 * np.mean(((e_t <= tt) & (e_r <= tr)).any(1))
            j = np.argmin(np.maximum(e_t / tt, e_r / tr), 1)
            rows = np.arange(len(j))
            print(f"| {root} | {name} | {tt:.3f} m, {tr:.2f}° | {thumb_frac} | {any_frac} | {inside:.0f} % | "
                  f"{np.median(e_t[rows, j]):.3f} m, {np.median(e_r[rows, j]):.2f}° |")


if __name__ == "__main__":
    main()
