"""Evaluation in the paper's protocol: per scene, test frames query a database of the scene's training frames.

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
import re
import sys
from pathlib import Path
from typing import Callable

import cv2
import jax.numpy as jnp
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

from distillpose_jax import atomic
from distillpose_jax import geometry as G
from distillpose_jax.data.images import network_images, pad_rows
from distillpose_jax.data.sevenscenes import SCENES, Scene
from distillpose_jax.eval.plots import (
    plot_cdfs,
    plot_head_scatter,
    plot_rejection,
    plot_trajectories,
)
from distillpose_jax.eval.tables import THRESHOLDS, markdown_tables
from distillpose_jax.inference import (
    LocalizeError,
    build_database,
    localize_batch,
    localize_ensemble,
)
from distillpose_jax.inference.search import nearest_neighbours

THUMB_SIZE = (32, 24)
HEAD_GAIN_KEYS = ("better_fraction", "t_better_fraction", "r_better_fraction", "median_delta_t_m", "median_delta_r_deg")


def head_gain(e_rt, e_rr, e_t, e_r) -> dict:
    """What the relative-pose head does to the retrieved neighbour's pose, per query.

    better_fraction: queries whose regressed pose scores better than the neighbour's (t / 0.1 m + r / 10 deg);
    t_ / r_better_fraction: strictly smaller translation / rotation error; median_delta_*: median of
    (regression error - retrieval error), negative when the head helps.
    """
    e_rt, e_rr, e_t, e_r = (np.asarray(x, np.float64) for x in (e_rt, e_rr, e_t, e_r))
    return {"better_fraction": float(np.mean(G.pose_score(e_t, e_r) < G.pose_score(e_rt, e_rr))),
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
    e_rt = np.asarray(G.translation_error(t_nn, t_true))
    e_rr = np.asarray(G.rotation_error_deg(q_nn, q_true))
    e_t = np.asarray(G.translation_error(t_hat, t_true))
    e_r = np.asarray(G.rotation_error_deg(q_hat, q_true))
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


def variant_name(name: str, head_step: float = 1.0, gate: float | None = None, top_k: int = 1) -> str:
    """'L1 (PL+PA+H)' -> 'L1 (PL+PA+H), half step' / ', gated' / ', step 0.3' / ', top-10 fusion': the extra
    rows' names."""
    parts = [name]
    if top_k != 1:
        parts.append(f"top-{top_k} fusion")
    if head_step != 1.0:
        parts.append("half step" if head_step == 0.5 else f"step {head_step:g}")
    if gate is not None:
        parts.append("gated")
    return ", ".join(parts)


def evaluate_model(model, scenes: dict[str, Scene], method: str = "distillpose", batch_size: int = 32,
                   progress: bool = True, name: str | None = None, store=None, head_step: float = 1.0,
                   gate: float | None = None, top_k: int = 1) -> RowResult:
    """One row: for each scene build the database from its training frames and localize its test frames.

    ``store``: an ``ImageStore`` of these scenes; rows then read its memmap instead of decoding every PNG
    again (the same resize, so the same pixels). ``head_step``, ``gate`` and ``top_k``: the extra variants of
    ``localize`` (the row is then named by ``variant_name``).
    """
    name = name or variant_name(model.name, head_step, gate, top_k)
    kw = {} if method == "nnnet" else {"head_step": head_step, "gate": gate, "top_k": top_k}

    def localizer(scene):
        db = build_database(model, scene.train, batch_size=batch_size, progress=False, store=store)
        return lambda chunk: localize_batch(chunk, db, method=method, **kw)

    kind = "nnnet" if method == "nnnet" else model.kind
    return _evaluate_rows(name, kind, model.workdir, scenes, model.image_size, localizer, batch_size, progress, store)


def ensemble_name(models) -> str:
    """'L1 (PL+PA+H), ensemble of 3' (members of different kinds: 'ensemble of 3: L1 (PL), L1 (PL+PA+H)')."""
    names = list(dict.fromkeys(m.name for m in models))
    return f"{names[0]}, ensemble of {len(models)}" if len(names) == 1 else f"ensemble of {len(models)}: {', '.join(names)}"


def evaluate_ensemble(models, scenes: dict[str, Scene], batch_size: int = 32, progress: bool = True,
                      name: str | None = None, store=None) -> RowResult:
    """The ensemble variant's row (``localize_ensemble``): every member localizes against its own database of
    the scene's training frames; retrieval is the mean of the members' neighbours' poses, regression the mean
    of their final poses. Members must share the input size (one image cache)."""
    models = list(models)
    sizes = sorted({m.image_size for m in models})
    if len(sizes) != 1:
        raise LocalizeError(f"ensemble members have different input sizes {sizes}: "
                         + ", ".join(f"{m.workdir or m.name} {m.image_size}" for m in models))

    def localizer(scene):
        dbs = [build_database(m, scene.train, batch_size=batch_size, progress=False, store=store) for m in models]
        return lambda chunk: localize_ensemble(chunk, dbs)

    return _evaluate_rows(name or ensemble_name(models), "ensemble", ",".join(m.workdir for m in models), scenes,
                          sizes[0], localizer, batch_size, progress, store)


def _evaluate_rows(name, kind, workdir, scenes, image_size, localizer, batch_size, progress, store) -> RowResult:
    per_scene, raw = {}, {}
    for sname, scene in scenes.items():
        if not scene.test:
            continue
        run = localizer(scene)
        imgs = network_images(scene.test, image_size, store)
        outs = []
        for start in tqdm(range(0, len(imgs), batch_size), desc=f"{name}: {sname}", unit="batch",
                          disable=not progress, file=sys.stderr, leave=False):
            chunk = imgs[start : start + batch_size]
            n = len(chunk)
            p = run(pad_rows(chunk, batch_size))
            outs.append((p.t[:n], p.q[:n], p.neighbour_t[:n], p.neighbour_q[:n], p.confidence[:n]))
        t_hat, q_hat, t_nn, q_nn, conf = (np.concatenate(x) for x in zip(*outs))
        t_true = np.stack([f.t for f in scene.test])
        q_true = np.stack([f.q for f in scene.test])
        per_scene[sname], raw[sname] = scene_metrics(t_true, q_true, t_nn, q_nn, t_hat, q_hat, conf)
        raw[sname]["sequence"] = np.array([f.sequence for f in scene.test])
    return RowResult(name, kind, workdir, per_scene, raw)


def thumbnail(images: np.ndarray) -> np.ndarray:
    """Normalised tiny grey image: 32x24 grey, zero mean, unit norm."""
    out = []
    for im in images:
        g = cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)
        g = g.reshape(-1) - g.mean()
        out.append(g / max(np.linalg.norm(g), 1e-6))
    return np.stack(out)


def evaluate_thumbnail(scenes: dict[str, Scene], size: int = 64, store=None) -> RowResult:
    """The sanity floor: nearest database frame by thumbnail, its pose taken as the answer."""
    per_scene, raw = {}, {}
    for sname, scene in scenes.items():
        if not scene.test:
            continue
        d = thumbnail(network_images(scene.train, size, store))
        qd = thumbnail(network_images(scene.test, size, store))
        d = jnp.asarray(d)
        idx = np.asarray(nearest_neighbours(jnp.asarray(qd), d, jnp.sum(d * d, -1))[0])[:, 0]
        t_db = np.stack([f.t for f in scene.train])[idx]
        q_db = np.stack([f.q for f in scene.train])[idx]
        t_true = np.stack([f.t for f in scene.test])
        q_true = np.stack([f.q for f in scene.test])
        per_scene[sname], raw[sname] = scene_metrics(t_true, q_true, t_db, q_db, t_db, q_db)
        raw[sname]["sequence"] = np.array([f.sequence for f in scene.test])
    return RowResult("Thumbnail (floor)", "thumbnail", "", per_scene, raw)


def is_seven_scenes(scenes: dict[str, Scene]) -> bool:
    return bool(scenes) and set(scenes) <= set(SCENES)


def row_tag(name: str) -> str:
    """A row's TensorBoard tag prefix: 'L1 (PL+PA+H)' -> 'L1_PL_PA_H' (tags allow only word characters, - . /)."""
    return re.sub(r"[^\w.-]+", "_", name).strip("_")


def write_tensorboard(rows: list[RowResult], tb_dir: str | Path, plot_dir: str | Path | None = None, step: int = 0) -> None:
    """Every row's averaged medians, threshold fractions and head gain as scalars (tags ``row_tag(name)/...``),
    and the plots as images (``plots/<file stem>``)."""
    with SummaryWriter(str(tb_dir)) as w:
        for r in rows:
            a, tag = r.average(), row_tag(r.name)
            for part in ("retrieval", "regression"):
                w.add_scalar(f"{tag}/{part}_t_median_m", a[part]["t_median_m"], step)
                w.add_scalar(f"{tag}/{part}_r_median_deg", a[part]["r_median_deg"], step)
            for k, v in a["thresholds"].items():
                w.add_scalar(f"{tag}/within_{k}", v, step)
            for k, v in a["head_gain"].items():
                w.add_scalar(f"{tag}/head_gain/{k}", v, step)
        for png in sorted(Path(plot_dir).glob("*.png")) if plot_dir else []:
            img = cv2.imread(str(png), cv2.IMREAD_COLOR)
            w.add_image(f"plots/{png.stem}", img[..., ::-1].copy(), step, dataformats="HWC")


def run_evaluation(rows_spec: list[tuple[str, Callable[[], RowResult]]], scenes: dict[str, Scene], root: str,
                   json_path: str | None = None, plot_dir: str | None = None,
                   tb_dir: str | None = None) -> tuple[str, list[RowResult]]:
    """Evaluate every (label, thunk) row in order, naming each on stderr as it starts; write the Markdown tables
    (returned), the JSON, the plots and TensorBoard events."""
    rows = []
    for i, (label, fn) in enumerate(rows_spec):
        print(f"row {i + 1}/{len(rows_spec)}: {label}", file=sys.stderr)
        rows.append(fn())
    md = markdown_tables(rows, with_paper=is_seven_scenes(scenes))
    if json_path:
        doc = {"dataset": str(root), "scenes": list(rows[0].scenes) if rows else [], "rows": [r.to_json() for r in rows]}
        atomic.write_json(json_path, doc, indent=1)
    if plot_dir:
        d = Path(plot_dir)
        d.mkdir(parents=True, exist_ok=True)
        plot_cdfs(rows, d / "error_cdf.png")
        plot_head_scatter(rows, d / "head_scatter.png")
        plot_rejection(rows, d / "error_vs_rejection.png")
        learned = [r for r in rows if r.kind == "distilled"] or [r for r in rows if r.kind != "thumbnail"] or rows
        plot_trajectories(learned[0], scenes, d)
    if tb_dir:
        write_tensorboard(rows, tb_dir, plot_dir)
    return md, rows
