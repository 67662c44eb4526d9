"""``localize(query, db)``: the DistillPose pipeline (and NN-Net's) on one image or a stack.

One jitted function per (model, database shape): encode the query, L2 nearest
neighbour over the database descriptors (matrix-product form with precomputed
norms), the relative pose head on [f_db, f_q], and composition with the
neighbour's absolute pose (paper: t = t_db + t_rel, q = q_db q_rel).

``localize_ensemble(query, [db_1, ..., db_K])`` is an extra, clearly named variant (not the paper's
method): K independently trained models, each with its own database, localize the query and their final
poses are averaged (``geometry.mean_pose``). On a small real scene the runs of one recipe with different
seeds make large and largely independent errors, so the mean is more reliable than any one of them
(docs/history.md, "The 3-seed ensemble").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from distillpose_jax import geometry
from distillpose_jax.localize_options import LocalizeOptions
from distillpose_jax.inference import confidence
from distillpose_jax.pnp import solve
from distillpose_jax.inference.database import Database, Pose, device_arrays
from distillpose_jax.inference.model import LoadedModel, LocalizeError, encoder_for, preprocess
from distillpose_jax.inference.nnnet import localize_nnnet
from distillpose_jax.inference.search import nearest_neighbours


@functools.lru_cache(maxsize=None)
def _localize_fn(model, layer: int, frame: str, encode: bool = True, head_step: float = 1.0, gate: float | None = None,
                 top_k: int = 1, candidates: int = 1):
    def fn(variables, images, desc, desc_sq, db_t, db_q, calibration):
        f_q = model.apply(variables, images, layer, method=type(model).embed_at) if encode else images
        idx_all, dist_k = nearest_neighbours(f_q, desc, desc_sq, max(top_k, candidates))
        idx_k, dist_k = idx_all[:, :top_k], dist_k[:, :top_k]
        b, k = idx_k.shape
        flat = idx_k.reshape(-1)
        f_rep = jnp.repeat(f_q, k, axis=0)  # each query against each of its k neighbours
        t_rel, q_rel = model.apply(variables, desc[flat], f_rep, layer, method=type(model).pose_at)
        if head_step != 1.0:
            t_rel, q_rel = geometry.partial_relative_pose(t_rel, q_rel, head_step)
        t, q = geometry.compose_pose(db_t[flat], db_q[flat], t_rel, q_rel, frame=frame)
        if k > 1:  # top-k fusion: the mean of the k composed poses
            t, q = geometry.mean_pose(t.reshape(b, k, 3), q.reshape(b, k, 4))
        idx, dist = idx_k[:, 0], dist_k[:, 0]
        conf = confidence.confidence(dist, calibration)
        if gate is not None:  # not confident: the neighbour's own pose
            keep = (conf >= gate)[:, None]
            t, q = jnp.where(keep, t, db_t[idx]), jnp.where(keep, q, db_q[idx])
        return t, q, idx, dist, conf, idx_all[:, :candidates]

    return jax.jit(fn)


class Localizer:
    """A model and its database, set up once: the model checked against the database, the database's device
    arrays (``database.device_arrays``) and, per variant, one jitted function (encode, search, head, compose).

    ``Localizer(model, db)(query, options)`` is ``localize(query, db, model=model, ...)`` without the per-call
    set-up: use it for a stream of queries. ``options``: a ``LocalizeOptions`` (the method, the extra variants and
    the PnP settings: ``localize``'s keywords in one object); ``backend`` is ``localize``'s; ``refine_images``: the
    images PnP sees, where the query given is already at the network's size (the evaluation's image cache);
    default the query itself; ``refine_intrinsics``: their camera (one, or one per query; default the database's
    scene camera).
    """

    def __init__(self, model: LoadedModel | None, db: Database):
        if len(db) == 0:
            raise LocalizeError("the database is empty")
        self.model, self.db = model, db
        self._file_encoders: dict[str, object] = {}
        if model is None:  # the geometric path alone: PnP on the database's points, no descriptors
            if db.geometry is None:
                raise LocalizeError("a database without geometry needs its model (bin/build-db --geometry builds one "
                                    "that localizes without a model)")
            self.arrays = None
            return
        db.check_model(model)
        self.arrays = device_arrays(db)

    def encoder(self, backend: str):
        """images -> query descriptors for ``backend`` (``model.encoder_for``; None for 'jax': the jitted
        function encodes); one ONNX Runtime session per exported file for the life of this Localizer."""
        if backend in ("jax", "onnx"):
            return encoder_for(self.model, backend)
        if str(backend) not in self._file_encoders:
            self._file_encoders[str(backend)] = encoder_for(self.model, backend)
        return self._file_encoders[str(backend)]

    def __call__(self, query, options: LocalizeOptions = LocalizeOptions(), backend: str = "jax", refine_images=None,
                 refine_intrinsics=None) -> Pose:
        model, db = self.model, self.db
        opts = options.check()
        if model is None:
            return self.by_points(query, opts, refine_intrinsics)
        method, head_step, gate, top_k, refine = opts.method, opts.head_step, opts.gate, opts.top_k, opts.refine
        if refine and db.geometry is None:
            raise LocalizeError("refine='pnp' needs a database with geometry (bin/build-db --geometry, or "
                                "build_database(..., geometry=scene))")
        pnp = opts.pnp or solve.PnPSettings()
        single = np.asarray(query).ndim == 3
        imgs = preprocess(query, model.image_size)
        embed = self.encoder(backend)
        if method == "nnnet":
            out = localize_nnnet(imgs, db, model, self.arrays, embed=embed)
        else:  # distillpose
            n_cand = min(pnp.for_points(db.geometry.point_kind).candidates, len(db)) if refine and pnp.retrieval == "descriptor" else 1
            fn = _localize_fn(model.model, model.layer, model.frame, embed is None, head_step, gate, min(top_k, len(db)),
                              n_cand)
            x = imgs if embed is None else np.asarray(embed(imgs), np.float32)
            outs = fn(model.variables, x, *self.arrays)  # dispatched: JAX returns before the device has finished
            inliers = None
            if refine:  # the query's ORB meanwhile (docs/history.md, "Speed")
                full = query if refine_images is None else refine_images
                full = [full] if np.ndim(full[0]) == 2 else list(full)  # one (H, W, 3) image, or B of them
                if len(full) != len(imgs):
                    raise LocalizeError(f"refine_images has {len(full)} images for {len(imgs)} queries")
                kps = solve.query_keypoints(full, pnp)
            t, q, idx, dist, conf, cand = (np.asarray(a) for a in outs)
            source = found = None
            if refine:
                solved = solve.solve_queries(full, len(t), db.geometry, db.t, db.q, cand, refine_intrinsics, pnp, kps)
                t, q = np.array(t, np.float32), np.array(q, np.float32)
                inliers, found = np.zeros(len(t), np.int64), np.zeros(len(t), np.int64)
                source = np.array(["head"] * len(t), object)
                for i, s in enumerate(solved):
                    if s is not None:
                        found[i] = s.found
                        if s.localized:
                            t[i], q[i], inliers[i], source[i] = s.t, s.q, s.inliers, "pnp"
            out = Pose(t, q, idx, [db.names[i] for i in idx], dist, db.t[idx], db.q[idx], conf, inliers, source, found)
        return _checked(out, single)

    def by_points(self, query, opts: LocalizeOptions, intrinsics=None) -> Pose:
        """The geometric path alone (no model): PnP on the database's points (``solve.solve_query``); where it
        finds under the minimum inliers the pose is the retrieved frame's, ``source`` 'retrieved' and ``inliers`` 0
        (not localized). ``distance`` and ``confidence`` are None: the inliers are the trust signal."""
        if opts.method != "distillpose" or opts.variants() not in ([], ["refine"]):
            raise LocalizeError(f"a database without a model localizes by PnP alone; {', '.join(opts.variants()) or opts.method} "
                                "need the paper's model (build the database with one)")
        db = self.db
        single = np.asarray(query).ndim == 3 if not isinstance(query, (list, tuple)) else False
        images = [query] if single else list(query)
        for i, img in enumerate(images):
            img = np.asarray(img)
            if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
                where = "" if single else f"query {i}: "
                raise LocalizeError(f"{where}a query is a uint8 (H, W, 3) RGB image, got {img.dtype} {img.shape}")
        solved = solve.solve_queries(images, len(images), db.geometry, db.t, db.q, None, intrinsics,
                                         opts.pnp or solve.PnPSettings())
        idx = np.array([s.retrieved for s in solved])
        out = Pose(np.stack([s.t for s in solved]).astype(np.float32), np.stack([s.q for s in solved]).astype(np.float32),
                   idx, [db.names[i] for i in idx], None, db.t[idx], db.q[idx], None,
                   np.array([s.inliers for s in solved]), np.array(["pnp" if s.localized else "retrieved" for s in solved],
                                                                   object), np.array([s.found for s in solved]))
        return _checked(out, single)


def _checked(out: Pose, single: bool) -> Pose:
    """``out`` refused where a pose is not finite; one query's row where ``single``."""
    bad = ~(np.all(np.isfinite(out.t), -1) & np.all(np.isfinite(out.q), -1))
    if np.any(bad):
        raise LocalizeError(f"{int(np.sum(bad))} of {len(out.t)} poses are not finite (query {int(np.argmax(bad))}): "
                            "the model or the database is damaged")
    if single:
        row = lambda a: None if a is None else a[0]  # noqa: E731
        out = Pose(out.t[0], out.q[0], out.index[0], out.name[0], row(out.distance), out.neighbour_t[0],
                   out.neighbour_q[0], row(out.confidence), row(out.inliers), row(out.source), row(out.found))
    return out


_last: list[Localizer] = []  # the last (model, database) pair's Localizer: a loop of localize calls sets up once


def localize(query, db: Database, method: str = "distillpose", model: LoadedModel | None = None,
             backend: str = "jax", head_step: float = 1.0, gate: float | None = None, top_k: int = 1,
             refine: str | None = None, refine_intrinsics=None, refine_settings=None) -> Pose:
    """Absolute camera pose of one query (H, W, 3) or a stack (B, H, W, 3) against ``db``, with ``model`` or
    the model the database was built or loaded with (a thin wrapper of ``Localizer``).

    ``method='distillpose'`` (default): one neighbour, P_layer, no filtering.
    ``method='nnnet'``: NN-Net's 5 neighbours and pose filtering (use a layer-4 database of a pretrained model).
    ``backend='onnx'`` runs the encoder with ONNX Runtime (faster on CPU, see the benchmark) and the
    search, head and composition in JAX (for either method); ``'jax'`` (default) is the reference; the path of
    an encoder ``bin/export`` wrote (``encoder.int8.onnx``) runs that file (refused if exported from another model).
    Every pose carries ``confidence`` in [0, 1] (``inference.confidence``: how close the query lies to the
    database, against the database's own frames), computed in the same pass.
    Two extra variants, not the paper's method (``method='distillpose'`` only): ``head_step`` in [0, 1] applies
    that fraction of the head's relative pose (``geometry.partial_relative_pose``; 0.5 averages the head's
    estimate with the neighbour's pose); ``gate`` keeps the neighbour's pose where ``confidence < gate``;
    ``top_k`` > 1 applies the head to each of the query's k nearest database entries and returns the mean of
    the k composed poses (``geometry.mean_pose``; NN-Net also fuses several neighbours). ``index``, ``name``,
    ``distance``, the neighbour's pose and the confidence stay those of the nearest entry.
    A database without a model (``build_database(None, frames, geometry=scene)``, ``bin/build-db`` without
    --workdir) is localized by PnP alone (``Localizer.by_points``): no training needed; where PnP finds too few
    inliers the pose is the retrieved frame's, ``Pose.source`` 'retrieved' and ``Pose.inliers`` 0.
    ``refine='pnp'`` (a change of method, needs a database with geometry): ORB matches of the full-resolution
    query against the database frames its bag of words retrieves, then RANSAC PnP on their 3-D points, again
    against the frames nearest that pose (``pnp.solve``); where it finds at least the minimum inliers
    (30 with database depth, 20 with triangulated points: ``solve.BY_POINTS``) the pose is PnP's, elsewhere
    the head's; ``Pose.inliers`` says which and how well. ``refine_settings``: a
    ``solve.PnPSettings`` (retrieval, candidates, second pass, minimum inliers).
    ``refine_intrinsics``: the query's camera (an ``Intrinsics``, or one per query of a stack; default the
    database's scene colour camera), scaled to the image's size; an image of another aspect is refused.
    """
    model = model or db.model
    if model is None and db.learned:
        raise LocalizeError("the database has no model: Database.load(path, model), build_database(model, ...) or "
                            "localize(..., model=model)")
    if not (_last and _last[0].model is model and _last[0].db is db):
        _last[:] = [Localizer(model, db)]
    return _last[0](query, LocalizeOptions(method, head_step, gate, top_k, refine, refine_settings), backend,
                    refine_intrinsics=refine_intrinsics)


def localize_batch(queries, db: Database, method: str = "distillpose", model: LoadedModel | None = None,
                   **kw) -> Pose:
    """``localize`` on a stack (B, H, W, 3); always returns batched arrays (``kw``: ``head_step``, ``gate``,
    ``top_k``)."""
    q = np.asarray(queries)
    if q.ndim != 4:
        raise LocalizeError(f"localize_batch takes a stack (B, H, W, 3), got shape {q.shape}")
    return localize(q, db, method, model, **kw)


def localize_ensemble(query, dbs, backend: str = "jax", **kw) -> Pose:
    """Mean pose of K models' ``localize`` (each database with its model, or a ``Localizer``) on one query or a
    stack. For a stream of queries pass Localizers: ``localize``'s own reuse keeps only the last pair's set-up,
    which K databases in turn would rebuild at every call.

    ``t``, ``q``: the mean of the members' final poses; ``neighbour_t``, ``neighbour_q``: the mean of their
    retrieved neighbours' poses (the ensemble's retrieval); ``index``, ``name`` and ``distance`` keep every
    member's neighbour on a last axis of length K (a list of K names for one query).
    """
    dbs = list(dbs)
    if not dbs:
        raise LocalizeError("an ensemble needs at least one database")
    options = LocalizeOptions(**kw).check()
    if options.refine:
        raise LocalizeError("refine='pnp' localizes with one model and its database, not an ensemble")
    outs = [m(query, options, backend) if isinstance(m, Localizer) else localize(query, m, backend=backend, **kw)
            for m in dbs]  # each refuses a database without its model

    def mean(t_field, q_field):  # members on axis -2, as mean_pose takes them
        t, q = geometry.mean_pose(np.stack([getattr(o, t_field) for o in outs], -2), np.stack([getattr(o, q_field) for o in outs], -2))
        return np.asarray(t), np.asarray(q)

    def per_member(field):  # members on a last axis
        return np.stack([getattr(o, field) for o in outs], -1)

    names = [o.name for o in outs]
    names = names if np.ndim(outs[0].index) == 0 else [list(n) for n in zip(*names)]
    conf = np.mean(np.stack([o.confidence for o in outs], -1), -1)  # the members' mean
    return Pose(*mean("t", "q"), per_member("index"), names, per_member("distance"), *mean("neighbour_t", "neighbour_q"),
                conf)
