"""A picture of each localized photo, to see why its pose is right or wrong (``bin/localize --pictures DIR``).

``matches_picture``: the query (as PnP saw it: undistorted where the lens was) beside the retrieved database frame,
with the query's ORB matches to the database frame nearest the pose: green where the pose explains the match (its
3-D point projects within the RANSAC threshold of the query keypoint), red where it does not; a line joins each
explained match to where its point lies in the database frame (projected with that frame's pose). Without the
database frame's image (a database moved away from its data) the query alone. ``scene_picture``: the database's
cameras, a sample of its 3-D points and the localized camera with its neighbour, seen from above the plane the
cameras spread over (their two main directions), in the capture's units. matplotlib is imported lazily.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from distillpose_jax import poses
from distillpose_jax.infra import atomic
from distillpose_jax.pnp import features, solve
from distillpose_jax.pnp.index import GeometryIndex

EXPLAINED_PX = solve.REPROJECTION_PX  # at 640 px wide, as RANSAC's threshold
MAX_LINES = 150  # lines drawn (evenly chosen among the explained matches): more hide the images


def explained_matches(image: np.ndarray, camera, t, q, index: GeometryIndex, frame: int):
    """(query pixels (M, 2), database world points (M, 3), explained (M,) bool) of the query's matches to
    database ``frame``'s keypoints with points; ``camera``: the query's pinhole camera at the image's size."""
    uv, desc = features.keypoints(image)
    d_db, p_db, v_db, _ = index.frame(frame)
    m = features.ratio_matches(desc, d_db)
    m = m[v_db[m[:, 1]]] if len(m) else m
    world = p_db[m[:, 1]].astype(np.float64)
    proj, depth = solve.project(world, t, q, camera)
    err = np.linalg.norm(proj - uv[m[:, 0]], axis=1)
    ok = (depth > 0) & (err < EXPLAINED_PX * camera.width / 640.0)
    return uv[m[:, 0]], world, ok


def matches_picture(path: Path, image: np.ndarray, camera, t, q, index: GeometryIndex, frame: int, frame_t, frame_q,
                    frame_image: np.ndarray | None, title: str) -> Path:
    """The query beside database ``frame`` with the matches (module docstring), written as a PNG at ``path``."""
    uv, world, ok = explained_matches(image, camera, t, q, index, frame)
    h = 480
    scale = h / image.shape[0]
    left = cv2.resize(image, (int(round(image.shape[1] * scale)), h), interpolation=cv2.INTER_AREA)
    canvas = left
    right_scale, offset = None, left.shape[1]
    if frame_image is not None:
        right_scale = h / frame_image.shape[0]
        right = cv2.resize(frame_image, (int(round(frame_image.shape[1] * right_scale)), h), interpolation=cv2.INTER_AREA)
        canvas = np.concatenate([left, right], 1)
    canvas = np.ascontiguousarray(canvas)
    for (x, y), good in zip(uv * scale, ok):
        cv2.circle(canvas, (int(x), int(y)), 3, (40, 200, 40) if good else (220, 40, 40), -1, cv2.LINE_AA)
    if right_scale is not None and ok.any():
        db_cam = index.intrinsics.scaled(frame_image.shape[1], frame_image.shape[0])
        where = solve.project(world[ok], frame_t, frame_q, db_cam)[0] * right_scale
        chosen = np.unique(np.linspace(0, ok.sum() - 1, min(MAX_LINES, int(ok.sum()))).astype(int))
        for a, b in zip((uv[ok] * scale)[chosen], where[chosen]):
            if np.all(np.isfinite(b)):
                cv2.line(canvas, (int(a[0]), int(a[1])), (int(b[0] + offset), int(b[1])), (40, 200, 40), 1, cv2.LINE_AA)
    lines = [title, f"{int(ok.sum())} of {len(ok)} matches to this frame explained by the pose (green)"]
    size = min(0.55, canvas.shape[1] / (9.5 * max(len(t) for t in lines)))  # both lines fit the width
    bar = np.full((16 + 24 * len(lines), canvas.shape[1], 3), 255, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(bar, text, (8, 24 + 24 * k), cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), 1, cv2.LINE_AA)
    return atomic.imwrite(path, cv2.cvtColor(np.concatenate([bar, canvas], 0), cv2.COLOR_RGB2BGR))


def plane_axes(centres: np.ndarray) -> np.ndarray:
    """(2, 3): the two main directions the camera centres spread over (a top-down view of a walk)."""
    c = centres - centres.mean(0)
    if len(c) < 3 or not np.any(c):
        return np.eye(3)[[0, 2]]
    return np.linalg.svd(c, full_matrices=False)[2][:2]


def scene_picture(path: Path, db_t: np.ndarray, db_q: np.ndarray, index: GeometryIndex | None, t, q, retrieved: int,
                  units: str, title: str, points: int = 4000) -> Path:
    """The database's cameras (grey, their viewing directions short lines), a sample of its 3-D points, the
    retrieved frame (blue) and the localized camera (red, with its viewing direction), from above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = plane_axes(np.asarray(db_t, np.float64))
    spread = float(np.ptp(np.asarray(db_t) @ axes.T, axis=0).max()) or 1.0
    arrow = 0.08 * spread

    def view(tt, qq):
        return np.asarray(tt) @ axes.T, (poses.rotation_of_quaternion(qq)[:, 2] @ axes.T) * arrow

    fig, ax = plt.subplots(figsize=(7, 6))
    if index is not None and index.valid.any():
        pts = index.points[index.valid]
        pick = np.random.default_rng(0).choice(len(pts), min(points, len(pts)), replace=False)
        xy = pts[pick] @ axes.T
        ax.scatter(xy[:, 0], xy[:, 1], s=1, color="0.8", label="3-D points (a sample)", zorder=1)
    for k, (tt, qq) in enumerate(zip(db_t, db_q)):
        c, d = view(tt, qq)
        ax.plot([c[0], c[0] + d[0]], [c[1], c[1] + d[1]], color="0.55", lw=0.6, zorder=2)
    cs = np.asarray(db_t) @ axes.T
    ax.scatter(cs[:, 0], cs[:, 1], s=6, color="0.45", label="database cameras", zorder=3)
    c, d = view(db_t[retrieved], db_q[retrieved])
    ax.scatter([c[0]], [c[1]], s=50, color="tab:blue", label="retrieved frame", zorder=4)
    ax.plot([c[0], c[0] + 2 * d[0]], [c[1], c[1] + 2 * d[1]], color="tab:blue", lw=2, zorder=4)
    c, d = view(t, q)
    ax.scatter([c[0]], [c[1]], s=80, marker="*", color="tab:red", label="localized camera", zorder=5)
    ax.plot([c[0], c[0] + 2 * d[0]], [c[1], c[1] + 2 * d[1]], color="tab:red", lw=2, zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    unit = "m" if units == "m" else "capture units"
    ax.set_xlabel(f"along the cameras' main direction ({unit})")
    ax.set_ylabel(f"across it ({unit})")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, framealpha=0.9)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return Path(path)
