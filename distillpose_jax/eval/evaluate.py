"""Evaluation in the paper's protocol: per scene, test frames query a database of the scene's training frames.

Rows: a fine-tuned workdir, a pretrained head L1..L4, the NN-Net baseline, the ensemble variant, the thumbnail
floor. The metrics and the JSON schema are ``eval.metrics``'s; the tables, JSON, plots and TensorBoard events
``eval.report``'s.
"""

from __future__ import annotations

import sys
from typing import Callable

import cv2
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from distillpose_jax import row_names
from distillpose_jax.data.images import network_images, pad_rows
from distillpose_jax.data.sevenscenes import Scene, load_color
from distillpose_jax.eval.metrics import RowResult, scene_metrics
from distillpose_jax.eval.report import write_report
from distillpose_jax.inference import (
    LocalizeError,
    Localizer,
    build_database,
    localize_ensemble,
)
from distillpose_jax.pnp import settings as pnp_settings
from distillpose_jax.pnp.settings import PnPSettings
from distillpose_jax.inference.search import nearest_neighbours
from distillpose_jax.localize_options import LocalizeOptions

THUMB_SIZE = (32, 24)


class RowRefused(LocalizeError):
    """A row that cannot say what its name claims (a PnP row over a database without 3-D points): the evaluation
    leaves it out and says why, never the head's numbers under the PnP label."""


def pnp_points(scenes: dict[str, Scene]) -> str:
    """What the PnP row's 3-D points will be, from the scenes' files: 'database depth' where every database frame
    has dense depth, 'triangulated points' where none has, else 'depth and triangulated points'."""
    has = [f.depth_path is not None and not sc.sparse_depth for sc in scenes.values() for f in sc.train]
    return row_names.points(depth=any(has), triangulated=not all(has))


def variant_name(name: str, options: LocalizeOptions = LocalizeOptions(), points: str = row_names.DEPTH_POINTS) -> str:
    """The extra rows' names (``row_names.variant``): 'L1 (PL+PA+H), half step', ', PnP on database depth' with
    the PnP settings (``options.pnp``) other than the default in brackets."""
    notes = []
    if options.refine == "pnp":
        notes = list(pnp_settings.labels(options.pnp or PnPSettings()))
    return row_names.variant(name, options.head_step, options.gate, options.top_k,
                             points if options.refine == "pnp" else None, tuple(n for n in notes if n))


def evaluate_model(model, scenes: dict[str, Scene], options: LocalizeOptions = LocalizeOptions(), batch_size: int = 32,
                   progress: bool = True, name: str | None = None, store=None) -> RowResult:
    """One row: for each scene build the database from its training frames and localize its test frames.

    ``store``: an ``ImageStore`` of these scenes; rows then read its memmap instead of decoding every PNG
    again (the same resize, so the same pixels). ``options``: how the row localizes (``LocalizeOptions``: the
    method, the extra variants of ``localize``; the row is then named by ``variant_name``). ``refine='pnp'``: the
    database also keeps its frames' geometry (depth, or points triangulated where there is none), and PnP sees the
    queries' full-resolution colour images (``pnp.solve``; ``options.pnp`` its settings).
    """
    options = options.check()
    method, refine = options.method, options.refine
    name = name or variant_name(model.name, options, pnp_points(scenes))

    def localizer(scene):
        db = build_database(model, scene.train, batch_size=batch_size, progress=False, store=store,
                            geometry=scene if refine else None)
        if refine and db.geometry.point_kind == "none":
            raise RowRefused(f"scene {scene.name}: {db.geometry.report()}")
        loc = Localizer(model, db)
        if not refine:
            return lambda chunk, frames: loc(chunk, options)

        def run(chunk, frames):  # each query's own camera where the capture has one per image
            pad = [None] * (len(chunk) - len(frames))  # the batch's padding rows: not refined (discarded)
            full = [load_color(f.color_path) for f in frames] + pad
            return loc(chunk, options, refine_images=full, refine_intrinsics=[f.intrinsics for f in frames] + pad)

        return run

    kind = "nnnet" if method == "nnnet" else model.kind
    return _evaluate_rows(name, kind, model.workdir, scenes, model.image_size, localizer, batch_size, progress, store)


def ensemble_name(models) -> str:
    """'L1 (PL+PA+H), ensemble of 3' (members of different kinds: 'ensemble of 3: L1 (PL), L1 (PL+PA+H)')."""
    return row_names.ensemble([m.name for m in models])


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
        members = [Localizer(m, build_database(m, scene.train, batch_size=batch_size, progress=False, store=store))
                   for m in models]  # set up once per scene, not once per batch
        return lambda chunk, frames: localize_ensemble(chunk, members)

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
        # one bar per row and scene, counted in queries; none where one batch does the whole scene (a bar of 1)
        bar = tqdm(total=len(imgs), desc=f"{name}: {sname}", unit="query", file=sys.stderr, leave=False,
                   disable=not progress or len(imgs) <= batch_size)
        for start in range(0, len(imgs), batch_size):
            chunk = imgs[start : start + batch_size]
            n = len(chunk)
            p = run(pad_rows(chunk, batch_size), scene.test[start : start + n])
            outs.append((p.t[:n], p.q[:n], p.neighbour_t[:n], p.neighbour_q[:n], p.confidence[:n]))
            bar.update(n)
        bar.close()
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
    return RowResult(row_names.THUMBNAIL, "thumbnail", "", per_scene, raw)


def run_evaluation(rows_spec: list[tuple[str, Callable[[], RowResult]]], scenes: dict[str, Scene], root: str,
                   json_path: str | None = None, plot_dir: str | None = None,
                   tb_dir: str | None = None, sources: dict | None = None) -> tuple[str, list[RowResult]]:
    """Evaluate every (label, thunk) row in order, naming each on stderr as it starts; then
    ``report.write_report``: the Markdown tables (returned), the JSON (recording ``sources``), the plots and
    TensorBoard events."""
    rows = []
    for i, (label, fn) in enumerate(rows_spec):
        print(f"row {i + 1}/{len(rows_spec)}: {label}", file=sys.stderr)
        try:
            rows.append(fn())
        except RowRefused as e:
            print(f"row {i + 1}/{len(rows_spec)}: left out: {e}", file=sys.stderr)
    return write_report(rows, scenes, root, json_path, plot_dir, tb_dir, sources), rows
