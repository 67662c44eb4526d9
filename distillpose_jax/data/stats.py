"""Statistics of pair lists: summary tables and the paper's distribution figures (PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distillpose_jax.infra import atomic
from distillpose_jax import geometry
from distillpose_jax.data.pairs import KINDS, PairList, Quadruplets
from distillpose_jax.data.sevenscenes import Scene, load_depth


def _frames(scenes: dict[str, Scene]):
    return {s: sc.by_name() for s, sc in scenes.items()}


def nnnet_columns(pairs: PairList, scenes: dict[str, Scene] | None = None, overlaps: dict | None = None) -> dict[str, dict[str, np.ndarray]]:
    """{'pairs': {'translation_m', 'rotation_deg'[, 'overlap']}} from the labels (and overlaps if given)."""
    cols = {
        "translation_m": np.linalg.norm(pairs.t, axis=-1),
        "rotation_deg": np.degrees(2 * np.arccos(np.clip(np.abs(pairs.q[:, 0]), 0, 1))),
    }
    if overlaps is not None:
        cols["overlap"] = overlaps
    return {"pairs": cols}


def quadruplet_columns(quads: Quadruplets, scenes: dict[str, Scene]) -> dict[str, dict[str, np.ndarray]]:
    frames = _frames(scenes)
    out = {}
    for k in KINDS:
        a = [frames[s][n] for s, n in zip(quads.scenes, quads.anchor)]
        b = [frames[s][n] for s, n in zip(quads.scenes, quads.partner[k])]
        t = np.linalg.norm(np.stack([f.t for f in a]) - np.stack([f.t for f in b]), axis=-1) if a else np.zeros(0)
        out[k] = {
            "translation_m": t,
            "rotation_deg": quads.rotation_deg[k],
            "overlap": np.minimum(quads.theta1[k], quads.theta2[k]),
        }
    return out


def summary_table(columns: dict[str, dict[str, np.ndarray]]) -> str:
    """count, median, 10th and 90th percentile per kind and column."""
    lines = [f"{'kind':<8} {'column':<14} {'count':>6} {'median':>9} {'p10':>9} {'p90':>9}"]
    for kind, cols in columns.items():
        for name, v in cols.items():
            if len(v) == 0:
                lines.append(f"{kind:<8} {name:<14} {0:>6} {'-':>9} {'-':>9} {'-':>9}")
                continue
            p10, med, p90 = np.percentile(v, [10, 50, 90])
            lines.append(f"{kind:<8} {name:<14} {len(v):>6} {med:>9.3f} {p10:>9.3f} {p90:>9.3f}")
    return "\n".join(lines)


def plot_distributions(columns: dict[str, dict[str, np.ndarray]], path: str | Path, title: str) -> Path:
    """Histograms of translational distance, rotational distance and frustum overlap per kind."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [("translation_m", "translational distance (m)"), ("rotation_deg", "rotational distance (deg)"),
             ("overlap", "frustum overlap (min of both directions)")]
    names = [n for n in names if any(n[0] in c for c in columns.values())]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.6))
    axes = np.atleast_1d(axes)
    for ax, (col, label) in zip(axes, names):
        for kind, cols in columns.items():
            if col in cols and len(cols[col]):
                ax.hist(cols[col], bins=40, alpha=0.55, label=f"{kind} (n={len(cols[col])})")
        ax.set_xlabel(label)
        ax.set_ylabel("pairs")
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def pair_overlaps(pairs: PairList, scenes: dict[str, Scene], stride: int = 8) -> np.ndarray | None:
    """min(theta1, theta2) for each pair, when all frames have depth (for plotting NN-Net lists)."""
    frames = _frames(scenes)
    out = np.empty(len(pairs))
    cache: dict = {}
    for i, (s, a, b) in enumerate(zip(pairs.scenes, pairs.db, pairs.query)):
        fa, fb = frames[s][a], frames[s][b]
        if fa.depth_path is None or fb.depth_path is None:
            return None
        intr = scenes[s].intrinsics
        vals = []
        for x, y in ((fa, fb), (fb, fa)):
            if x.depth_path not in cache:
                cache[x.depth_path] = load_depth(x.depth_path)
            vals.append(float(geometry.frustum_overlap(cache[x.depth_path], x.pose, y.pose, intr.K, intr.image_size, stride)))
        out[i] = min(vals)
    return out
