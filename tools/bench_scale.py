"""``bin/benchmark --section scale``: the geometric path's cost as its database grows from a room to a building.

The real frames of one scene (``--data``, with depth) are the room the queries are in. A database of N frames is
that room plus N - room distractor frames: the room's own training frames mirrored, colour-inverted, or both, each
at several crops and zooms. ORB is not invariant to a mirror (its binary tests are not symmetric) nor to an
inversion (every test flips), so each family is a new set of descriptors with a real image's statistics: other
places, as a building holds, with their own 3-D points (the source frame's depth, lifted). Each transformed copy
of the room keeps the room's walk (its frames' poses moved together) and is placed ``SPACING`` from the others and
the room, never within reach of a query: another room that several frames see, as a building's are (frames placed
one by one, each alone, would favour any ranking that trusts a place several frames see). Per size: the query's time by stage (ORB, words, scores, matching, the rest: RANSAC,
the second pass, matches by projection), the recall at 1 / 3 / 10 of a usable frame (within 0.5 m and 30 deg), the
share of queries PnP puts within 10 cm / 10 deg, the geometry's size on disk and in memory (the arrays it holds;
its per-keypoint arrays are memory-mapped from the file and counted apart), and the build time per frame. No figure here depends on a model.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

FAMILIES = ("mirror", "invert", "mirror+invert")
ZOOMS = (1.0, 1.15, 1.3, 1.5, 1.75, 2.0)
SPACING = 100.0  # metres between two distractor rooms' places
SIZES = (1_000, 7_000, 30_000)
USABLE_M, USABLE_DEG = 0.5, 30.0  # a database frame this near a query's true pose is usable (the recall's test)


def usable_frames(db_t: np.ndarray, db_q: np.ndarray, t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Which database frames (N,) are usable for the query whose true pose is (t, q): within ``USABLE_M`` and
    ``USABLE_DEG`` (the angle ``2 acos |q_db . q|``)."""
    from distillpose_jax.poses import pose_errors

    e_t, e_r = pose_errors(db_t, db_q, t, q)
    return (e_t < USABLE_M) & (e_r < USABLE_DEG)


def transform(img: np.ndarray, family: str, zoom: float, rng: np.random.Generator):
    """(image, map back): the image mirrored and / or inverted, cropped to 1 / zoom of it at a random place and
    resized to its size; ``map back`` takes the new image's pixels to the source's."""
    h, w = img.shape[:2]
    out = img[:, ::-1] if "mirror" in family else img
    out = 255 - out if "invert" in family else out
    cw, ch = int(round(w / zoom)), int(round(h / zoom))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    out = cv2.resize(np.ascontiguousarray(out[y0:y0 + ch, x0:x0 + cw]), (w, h), interpolation=cv2.INTER_AREA)

    def back(uv):
        x = uv[:, 0] * cw / w + x0
        return np.stack([(w - 1 - x) if "mirror" in family else x, uv[:, 1] * ch / h + y0], 1)

    return out, back


def distractors(scene, count: int, seed: int = 0, progress: bool = True):
    """``count`` distractor frames of ``scene``'s training frames: per frame (uv, descriptors, points, valid, pose)."""
    from tqdm import tqdm

    from distillpose_jax.data.sevenscenes import load_color, load_depth
    from distillpose_jax.pnp import index as geo_index
    from distillpose_jax.pnp.features import keypoints
    from distillpose_jax.pnp.triangulation import workers

    frames = scene.train
    specs = [(frames[i % len(frames)], FAMILIES[(i // len(frames)) % 3], ZOOMS[(i // (3 * len(frames))) % len(ZOOMS)], i)
             for i in range(count)]

    def one(spec):
        f, family, zoom, i = spec
        rng = np.random.default_rng([seed, i])
        img, back = transform(load_color(f.color_path), family, zoom, rng)
        uv, desc = keypoints(img)
        desc = desc if desc is not None else np.zeros((0, 32), np.uint8)
        h, w = img.shape[:2]
        cam = (f.intrinsics or scene.color_camera).scaled(w, h)
        ok, world = geo_index.lift(back(uv), load_depth(f.depth_path), cam, f.intrinsics or scene.intrinsics, f.pose)
        block = i // len(frames)  # one transformed copy of the room: one place
        place = SPACING * (1 + np.array([block % 30, (block // 30) % 30, block // 900], np.float64))
        pts = np.zeros((len(uv), 3), np.float32)
        pts[ok] = world + place.astype(np.float32)
        pose = f.pose.copy()
        pose[:3, 3] += place
        return None, desc, pts, ok, pose  # the keypoints' pixels are not needed: the points stand for them

    with concurrent.futures.ThreadPoolExecutor(max_workers=workers()) as pool:
        return list(tqdm(pool.map(one, specs), total=count, unit="frame", desc="scale: distractor frames",
                         disable=not progress))


def assemble(room, extra, levels: int | None = None):
    """A ``GeometryIndex`` of the room's frames and the distractors ``extra``, with a vocabulary learnt from all of
    their descriptors (as ``build_geometry`` learns it); ``levels`` None: the vocabulary's own choice for the size."""
    from distillpose_jax.pnp import index as geo_index
    from distillpose_jax.pnp.vocabulary import Vocabulary, levels_for

    n_room = len(room)
    per = [room.descriptors[room.offsets[i]:room.offsets[i + 1]] for i in range(n_room)] + [e[1] for e in extra]
    offsets = np.concatenate([[0], np.cumsum([len(d) for d in per])]).astype(np.int64)
    desc = np.concatenate(per)
    pts = np.concatenate([room.points] + [e[2] for e in extra])
    valid = np.concatenate([room.valid] + [e[3] for e in extra])
    vocab = Vocabulary.train(desc, levels=levels or levels_for(len(desc)))
    sources = np.concatenate([room.sources, np.full(len(extra), geo_index.DEPTH, np.uint8)])
    angles = np.where(valid, 180, 0).astype(np.uint8)
    corrections = np.tile(np.eye(4), (len(offsets) - 1, 1, 1))
    return geo_index.GeometryIndex(offsets, desc, pts, valid, room.intrinsics, vocab.words(desc), vocab, sources,
                                   angles, corrections)


def resident_and_mapped(index) -> tuple[int, int]:
    """(bytes the process holds for the index once a query has run: its arrays, the vocabulary, the inverted file
    and the match table; bytes memory-mapped from its file: pages the kernel reads as queries touch them and may
    drop again, so not memory the database needs)."""
    held, mapped, seen = 0, 0, set()

    def add(a):
        nonlocal held, mapped
        key = (a.__array_interface__["data"][0], a.nbytes) if isinstance(a, np.ndarray) else None
        if key is not None and key not in seen:  # one buffer seen through two views counts once
            seen.add(key)
            base = a
            while isinstance(base.base, np.ndarray) and not isinstance(base, np.memmap):
                base = base.base
            if isinstance(a, np.memmap) or isinstance(base, np.memmap):
                mapped += a.nbytes
            else:
                held += a.nbytes

    for f in dataclasses.fields(index):
        add(getattr(index, f.name))
    for c in index.vocabulary.centers:
        add(c)
    for obj in (index.bow, index.nodes):
        for f in dataclasses.fields(obj):
            add(getattr(obj, f.name))
    return held, mapped


def saved_and_loaded(index, folder) -> tuple[int, object]:
    """(bytes on disk, the index read back): the geometry block written as a database file stores it and loaded as
    ``Database.load`` loads it, its per-keypoint arrays memory-mapped (``pnp.index.file_arrays``)."""
    from distillpose_jax.pnp import index as geo_index

    meta, arrays = index.to_arrays()
    path = Path(folder) / "geometry.npz"
    np.savez(path, **arrays)
    with np.load(path) as z:
        loaded = geo_index.GeometryIndex.from_arrays(geo_index.file_arrays(z, path), meta, len(index), str(path))
    return path.stat().st_size, loaded


def query_stages(index, scene, db_t, db_q, settings, imgs) -> dict:
    """Per query its stages' times (ms) and outcome on ``index``, medians and 90th percentiles over the queries."""
    from distillpose_jax import geometry
    from distillpose_jax.pnp import features, solve

    stages = {k: [] for k in ("orb", "words", "scores", "matching", "rest", "total")}
    rec, rec_score = {1: [], 3: [], 10: []}, {1: [], 3: [], 10: []}
    within = []
    for f, img in zip(scene.test, imgs):
        cam = scene.color_camera.scaled(img.shape[1], img.shape[0])
        t0 = time.perf_counter()
        uv, desc = features.keypoints(img, settings.query_features)
        t1 = time.perf_counter()
        words = index.vocabulary.words(desc)
        t2 = time.perf_counter()
        scores = index.bow.scores(words)
        order = solve.ranked_by_bow(scores, 10, db_t, db_q, settings.group_frames)
        t3 = time.perf_counter()
        features.node_matches(desc, words // index.node_size, index.nodes, order[:settings.candidates])
        t4 = time.perf_counter()
        got = solve.solve_query(img, index, db_t, db_q, cam, settings, features_q=(uv, desc))
        t5 = time.perf_counter()
        # solve_query quantizes, scores and matches again: the rest is what it spends beyond those
        stages["orb"].append(t1 - t0), stages["words"].append(t2 - t1), stages["scores"].append(t3 - t2)
        stages["matching"].append(t4 - t3)
        stages["rest"].append(max((t5 - t4) - (t4 - t1), 0.0))
        stages["total"].append((t1 - t0) + (t5 - t4))
        by_score = solve.smallest(-scores, 10)  # outside the timed stages: the recall by each frame's own score
        usable = usable_frames(db_t, db_q, f.t, f.q)
        for k in rec:
            rec[k].append(bool(usable[order[:k]].any()))
            rec_score[k].append(bool(usable[by_score[:k]].any()))
        err_t = float(np.linalg.norm(got.t - f.t))
        err_r = float(geometry.rotation_error_deg(got.q, f.q)) if got.localized else 180.0
        within.append(got.localized and err_t < 0.1 and err_r < 10)
    out = {f"{k}_ms": float(1000 * np.median(v)) for k, v in stages.items()}
    out["total_p90_ms"] = float(1000 * np.percentile(stages["total"], 90))
    out["usable_recall"] = {k: float(np.mean(v)) for k, v in rec.items()}  # the ranking PnP uses
    out["usable_recall_by_score"] = {k: float(np.mean(v)) for k, v in rec_score.items()}  # each frame's own score
    out["within_10cm_10deg"] = float(np.mean(within))
    return out


def scale_section(data: str, sizes=SIZES, scene_name: str | None = None, progress: bool = True,
                  levels: int | None = None, settings=None) -> dict:
    """The figures per database size (module docstring), one process, one scene's queries; ``settings``: the
    ``PnPSettings`` the queries are solved with (default the defaults; ``bin/benchmark``'s ``--pnp-*`` flags)."""
    from distillpose_jax.data.sevenscenes import load_color, load_dataset
    from distillpose_jax.infra.errors import ConfigError
    from distillpose_jax.pnp import solve
    from distillpose_jax.poses import quaternion_of_rotation_vector

    scenes = load_dataset(data)
    name = scene_name or next(n for n, s in scenes.items() if s.test)
    sc = scenes[name]
    if min(sizes) < len(sc.train):
        raise ConfigError(f"--scale-sizes: {min(sizes)} frames is fewer than the room's own {len(sc.train)} "
                          f"({data}, scene {name}): each size is the room and distractors")
    t0 = time.perf_counter()
    room = solve.build_geometry(sc.train, sc.color_camera, sc.intrinsics, progress=progress)
    room_ms = 1000 * (time.perf_counter() - t0) / len(sc.train)
    need = max(sizes) - len(sc.train)
    t0 = time.perf_counter()
    extra = distractors(sc, max(need, 0), progress=progress)
    extra_ms = 1000 * (time.perf_counter() - t0) / max(need, 1)
    imgs = [load_color(f.color_path) for f in sc.test]
    out = {"scene": name, "room_frames": len(sc.train), "queries": len(sc.test), "room_build_ms_per_frame": room_ms,
           "distractor_features_ms_per_frame": extra_ms, "sizes": {}}
    for n in sizes:
        t0 = time.perf_counter()
        part = extra[: n - len(sc.train)]
        index = assemble(room, part, levels)
        vocab_s = time.perf_counter() - t0
        db_t = np.concatenate([np.stack([f.t for f in sc.train])] + [[e[4][:3, 3]] for e in part])
        db_q = np.concatenate([np.stack([f.q for f in sc.train])] +
                              [[quaternion_of_rotation_vector(cv2.Rodrigues(e[4][:3, :3])[0][:, 0])] for e in part])
        with tempfile.TemporaryDirectory() as folder:
            disk, index = saved_and_loaded(index, folder)
            chosen = (settings or solve.PnPSettings()).check().for_points(index.point_kind)
            index.bow, index.nodes  # built on first use: not part of the first query's time
            r = query_stages(index, sc, db_t, db_q, chosen, imgs)
            r |= {"frames": n, "words": index.vocabulary.n_words,
                  "keypoints_per_frame": float(len(index.descriptors) / n), "disk_bytes_per_frame": disk / n,
                  "vocabulary_and_assembly_s": vocab_s}
            held, mapped = resident_and_mapped(index)
            r |= {"memory_bytes_per_frame": held / n, "mapped_bytes_per_frame": mapped / n}
            del index
        out["sizes"][str(n)] = r
        if progress:
            print(f"scale: {n} frames: query {r['total_ms']:.1f} ms (p90 {r['total_p90_ms']:.1f}; scores "
                  f"{r['scores_ms']:.2f} ms), usable@3 {100 * r['usable_recall'][3]:.0f} %, within 10 cm / 10 deg "
                  f"{100 * r['within_10cm_10deg']:.0f} %, {r['memory_bytes_per_frame'] / 1e3:.0f} KB/frame in memory, "
                  f"{r['disk_bytes_per_frame'] / 1e3:.0f} KB on disk", flush=True)
    return out


def plot(result: dict, path) -> Path:
    """The section's figures against the database's size (log scale), one panel each: the query's time by stage,
    recall and accuracy, bytes a frame in memory, mapped and on disk."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from distillpose_jax.infra import atomic

    sizes = sorted(result["sizes"].values(), key=lambda r: r["frames"])
    n = [r["frames"] for r in sizes]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    bottom = np.zeros(len(n))
    for key, label in (("orb_ms", "ORB"), ("words_ms", "words"), ("scores_ms", "scores"), ("matching_ms", "matching"),
                       ("rest_ms", "RANSAC, second pass, by projection")):
        v = np.array([r[key] for r in sizes])
        ax[0].fill_between(n, bottom, bottom + v, label=label, alpha=0.8, step=None)
        bottom += v
    ax[0].plot(n, [r["total_p90_ms"] for r in sizes], "k--", label="total, 90th percentile")
    ax[0].set(xscale="log", xlabel="database frames", ylabel="ms a query (median)", title="query time by stage")
    ax[1].plot(n, [100 * r["usable_recall"]["3"] if "3" in r["usable_recall"] else 100 * r["usable_recall"][3]
                   for r in sizes], "o-", label="a usable frame in the top 3")
    ax[1].plot(n, [100 * r["within_10cm_10deg"] for r in sizes], "s-", label="PnP within 10 cm / 10 deg")
    ax[1].set(xscale="log", xlabel="database frames", ylabel="% of the queries", ylim=(0, 101), title="accuracy")
    for key, label, style in (("memory_bytes_per_frame", "held in memory", "o-"),
                              ("mapped_bytes_per_frame", "memory-mapped from the file", "s--"),
                              ("disk_bytes_per_frame", "on disk", "^-")):
        ax[2].plot(n, [r[key] / 1e3 for r in sizes], style, label=label)
    ax[2].set(xscale="log", xlabel="database frames", ylabel="KB a frame", title="size")
    for a in ax:
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=8)
    fig.suptitle(f"the geometric path as the database grows: {result['scene']}'s {result['queries']} queries, "
                 f"{result['room_frames']} room frames + distractors", fontsize=10)
    fig.tight_layout()
    atomic.savefig(fig, path, dpi=100)
    plt.close(fig)
    return Path(path)


if __name__ == "__main__":  # python tools/bench_scale.py RESULT.json PLOT.png: the plot of a run's figures
    import json
    import sys

    res = json.loads(Path(sys.argv[1]).read_text())
    plot(res.get("scale", res), sys.argv[2])
