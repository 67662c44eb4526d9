"""Metrics of an evaluation row, in the paper's protocol (what ``eval.evaluate`` computes and ``eval.report`` writes).

For every row (a fine-tuned workdir, a pretrained head L1..L4, the NN-Net
baseline, the thumbnail floor) and scene this reports the median translation (m)
and rotation (deg) error of the retrieved neighbour ('Information Retrieval',
the paper's first table) and of the final pose ('Pose Regression', the second),
their average over scenes (mean of medians), and the fraction of queries within
5 cm / 5 deg, 10 cm / 10 deg and 25 cm / 10 deg.

JSON schema (``--json FILE``)::

    {"dataset": str, "scenes": [str], "rows": [
      {"name": str, "kind": str, "workdir": str,
       "scenes": {scene: {"retrieval": {"t_median_m", "r_median_deg"},
                          "regression": {"t_median_m", "r_median_deg"},
                          "thresholds": {"5cm_5deg", "10cm_10deg", "25cm_10deg"}, "queries": int}},
       "average": {same keys, means over scenes}}]}

Rows whose poses carry a confidence (every learned row) add, per scene, ``"confidence"`` (medians of the 80 %
most confident queries and of all: ``t_median_m``, ``r_median_deg``, ``t_median_all_m``, ``r_median_all_deg``,
``kept_fraction``) and ``"rejection"`` (medians after rejecting 0 .. 90 % of the least confident queries).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from distillpose_jax import geometry, poses

THRESHOLDS = {"5cm_5deg": (0.05, 5.0), "10cm_10deg": (0.10, 10.0), "25cm_10deg": (0.25, 10.0)}
HEAD_GAIN_KEYS = ("better_fraction", "t_better_fraction", "r_better_fraction", "median_delta_t_m", "median_delta_r_deg")


def head_gain(e_rt, e_rr, e_t, e_r) -> dict:
    """What the relative-pose head does to the retrieved neighbour's pose, per query.

    better_fraction: queries whose regressed pose scores better than the neighbour's (t / 0.1 m + r / 10 deg);
    t_ / r_better_fraction: strictly smaller translation / rotation error; median_delta_*: median of
    (regression error - retrieval error), negative when the head helps.
    """
    e_rt, e_rr, e_t, e_r = (np.asarray(x, np.float64) for x in (e_rt, e_rr, e_t, e_r))
    return {"better_fraction": float(np.mean(poses.pose_score(e_t, e_r) < poses.pose_score(e_rt, e_rr))),
            "t_better_fraction": float(np.mean(e_t < e_rt)), "r_better_fraction": float(np.mean(e_r < e_rr)),
            "median_delta_t_m": float(np.median(e_t - e_rt)), "median_delta_r_deg": float(np.median(e_r - e_rr))}


@dataclasses.dataclass
class RowResult:
    name: str
    kind: str
    workdir: str
    scenes: dict  # scene -> metrics
    raw: dict  # scene -> per-query arrays (for plots)

    def average(self) -> dict:
        names = list(self.scenes)
        avg = {}
        for part in ("retrieval", "regression"):
            avg[part] = {k: float(np.mean([self.scenes[s][part][k] for s in names])) for k in ("t_median_m", "r_median_deg")}
        avg["thresholds"] = {k: float(np.mean([self.scenes[s]["thresholds"][k] for s in names])) for k in THRESHOLDS}
        avg["head_gain"] = {k: float(np.mean([self.scenes[s]["head_gain"][k] for s in names])) for k in HEAD_GAIN_KEYS}
        if names and all("confidence" in self.scenes[s] for s in names):
            keys = self.scenes[names[0]]["confidence"]
            avg["confidence"] = {k: float(np.mean([self.scenes[s]["confidence"][k] for s in names])) for k in keys}
        avg["queries"] = int(sum(self.scenes[s]["queries"] for s in names))
        return avg

    def to_json(self) -> dict:
        return {"name": self.name, "kind": self.kind, "workdir": self.workdir, "scenes": self.scenes,
                "average": self.average()}


CONFIDENT_FRACTION = 0.8  # 'the 80 % most confident queries'


def confidence_ranking(e_t, e_r, conf, keep: float = CONFIDENT_FRACTION) -> dict:
    """How well a confidence ranks the errors: medians of the ``keep`` most confident queries against all.

    Ties at the cut are broken by query order (a stable sort), so exactly ``round(keep * n)`` are kept.
    """
    e_t, e_r, conf = (np.asarray(x, np.float64) for x in (e_t, e_r, conf))
    n_keep = max(1, int(round(keep * len(e_t))))
    top = np.argsort(-conf, kind="stable")[:n_keep]
    return {"kept_fraction": n_keep / len(e_t), "t_median_m": float(np.median(e_t[top])),
            "r_median_deg": float(np.median(e_r[top])), "t_median_all_m": float(np.median(e_t)),
            "r_median_all_deg": float(np.median(e_r))}


def rejection_curve(e_t, e_r, conf, fractions=np.linspace(0.0, 0.9, 10)) -> dict:
    """Median errors of the queries kept after rejecting the given fractions of least confident ones."""
    e_t, e_r, conf = (np.asarray(x, np.float64) for x in (e_t, e_r, conf))
    order = np.argsort(-conf, kind="stable")
    t, r = [], []
    for f in fractions:
        kept = order[: max(1, int(round((1 - f) * len(order))))]
        t.append(float(np.median(e_t[kept])))
        r.append(float(np.median(e_r[kept])))
    return {"rejected": [float(f) for f in fractions], "t_median_m": t, "r_median_deg": r}


def scene_metrics(t_true, q_true, t_nn, q_nn, t_hat, q_hat, confidence=None) -> tuple[dict, dict]:
    e_rt = np.asarray(geometry.translation_error(t_nn, t_true))
    e_rr = np.asarray(geometry.rotation_error_deg(q_nn, q_true))
    e_t = np.asarray(geometry.translation_error(t_hat, t_true))
    e_r = np.asarray(geometry.rotation_error_deg(q_hat, q_true))
    metrics = {
        "retrieval": {"t_median_m": float(np.median(e_rt)), "r_median_deg": float(np.median(e_rr))},
        "regression": {"t_median_m": float(np.median(e_t)), "r_median_deg": float(np.median(e_r))},
        "thresholds": {k: float(np.mean((e_t <= a) & (e_r <= b))) for k, (a, b) in THRESHOLDS.items()},
        "retrieval_thresholds": {k: float(np.mean((e_rt <= a) & (e_rr <= b))) for k, (a, b) in THRESHOLDS.items()},
        "head_gain": head_gain(e_rt, e_rr, e_t, e_r),
        "queries": int(len(e_t)),
    }
    raw = {"e_t": e_t, "e_r": e_r, "e_rt": e_rt, "e_rr": e_rr, "t_true": np.asarray(t_true), "t_nn": np.asarray(t_nn),
           "t_hat": np.asarray(t_hat)}
    if confidence is not None:
        metrics["confidence"] = confidence_ranking(e_t, e_r, confidence)
        metrics["rejection"] = rejection_curve(e_t, e_r, confidence)
        raw["confidence"] = np.asarray(confidence)
    return metrics, raw
