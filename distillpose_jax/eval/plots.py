"""Plots of an evaluation: error CDFs of every row, top-down trajectories. matplotlib is imported lazily."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distillpose_jax import atomic
from distillpose_jax.data.sevenscenes import Scene
from distillpose_jax.eval.metrics import RowResult



def plot_cdfs(rows: list[RowResult], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = plt.get_cmap("tab20").colors  # 17 rows in the full study: the default cycle repeats after 10
    pooled = [[], []]
    for i, r in enumerate(rows):
        errs = [np.concatenate([v[k] for v in r.raw.values()]) for k in ("e_t", "e_r")]
        for ax, e, acc in zip(axes, errs, pooled):
            s = np.sort(e)
            acc.append(s)
            ax.plot(s, np.arange(1, len(s) + 1) / len(s), label=r.name, color=colours[i % 20],
                    linestyle=("-", "--", ":")[(i // 20) % 3])
    for ax, acc in zip(axes, pooled):  # a few huge outliers (NN-Net) would squash every curve to the left
        ax.set_xlim(0, float(np.quantile(np.concatenate(acc), 0.98)) * 1.05 if acc else 1.0)
    axes[0].set_xlabel("translation error (m)")
    axes[1].set_xlabel("rotation error (deg)")
    for ax in axes:
        ax.set_ylabel("fraction of queries")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.suptitle("Pose regression error CDFs (x axis to the 98th percentile of all rows)")
    fig.tight_layout()
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(row: RowResult, scenes: dict[str, Scene], out_dir: Path) -> list[Path]:
    """Top-down view per scene (the two main axes of the training camera centres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for sname, raw in row.raw.items():
        train = np.stack([f.t for f in scenes[sname].train])
        mean = train.mean(0)
        _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
        proj = lambda x: (x - mean) @ vt[:2].T  # noqa: E731
        fig, ax = plt.subplots(figsize=(8.5, 5))
        ax.plot(*proj(train).T, ".", color="0.8", ms=2, label="database (train)")
        seqs = raw.get("sequence", np.zeros(len(raw["t_true"]), int))
        for k, seq in enumerate(dict.fromkeys(seqs.tolist())):  # one line per test sequence, never joined across
            ax.plot(*proj(raw["t_true"][seqs == seq]).T, "-", color="k", lw=1,
                    label="ground truth (test sequences)" if k == 0 else None)
        ax.plot(*proj(raw["t_nn"]).T, "x", color="tab:orange", ms=3, label="retrieved neighbour")
        ax.plot(*proj(raw["t_hat"]).T, ".", color="tab:blue", ms=3, label=f"predicted ({row.name})")
        ax.set_aspect("equal")
        units = "m" if getattr(scenes[sname], "units", "m") == "m" else "the capture's units"
        ax.set_xlabel(f"first principal axis of the database cameras ({units})")
        ax.set_ylabel(f"second principal axis ({units})")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # beside, not on, the points
        ax.set_title(f"{sname}: top-down trajectory")
        fig.tight_layout()
        p = out_dir / f"trajectory_{sname}.png"
        atomic.savefig(fig, p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def plot_head_scatter(rows: list, path: Path) -> Path:
    """Per query, retrieval error (x) against regression error (y), translation and rotation; below the
    diagonal the head improved on its neighbour. One colour per row (rows whose head is the identity skipped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    colours = plt.get_cmap("tab20").colors
    shown = [r for r in rows if r.kind != "thumbnail"]
    for i, r in enumerate(shown):
        for ax, (x, y) in zip(axes, (("e_rt", "e_t"), ("e_rr", "e_r"))):
            xs = np.concatenate([v[x] for v in r.raw.values()])
            ys = np.concatenate([v[y] for v in r.raw.values()])
            ax.scatter(xs, ys, s=6, alpha=0.6, color=colours[i % 20], label=r.name)
    for ax, unit in zip(axes, ("m", "deg")):
        lim = ax.get_xlim()[1], ax.get_ylim()[1]
        top = max(lim)
        ax.plot([0, top], [0, top], color="k", lw=0.8)
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_xlabel(f"retrieved neighbour's error ({unit})")
        ax.set_ylabel(f"regressed pose's error ({unit})")
        ax.grid(alpha=0.3)
    axes[0].set_title("translation")
    axes[1].set_title("rotation")
    axes[1].legend(fontsize=7, loc="upper left", markerscale=2)
    fig.suptitle("Head gain per query: below the diagonal the head improved on its neighbour")
    fig.tight_layout()
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_rejection(rows: list, path: Path) -> Path:
    """Median translation and rotation error of the queries kept against the fraction rejected as least
    confident (``Pose.confidence``), pooled over scenes; a confidence that ranks errors well falls to the right.
    Rows without a confidence (the thumbnail) are skipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    colours = plt.get_cmap("tab20").colors
    fractions = np.linspace(0.0, 0.9, 19)
    shown = [r for r in rows if all("confidence" in v for v in r.raw.values()) and r.raw]
    for i, r in enumerate(shown):
        conf = np.concatenate([v["confidence"] for v in r.raw.values()])
        order = np.argsort(-conf, kind="stable")
        for ax, key in zip(axes, ("e_t", "e_r")):
            err = np.concatenate([v[key] for v in r.raw.values()])[order]
            ys = [np.median(err[: max(1, int(round((1 - f) * len(err))))]) for f in fractions]
            ax.plot(100 * fractions, ys, "-", color=colours[i % 20], label=r.name)
    for ax, unit in zip(axes, ("m", "deg")):
        ax.set_xlabel("queries rejected as least confident (%)")
        ax.set_ylabel(f"median error of the rest ({unit})")
        ax.grid(alpha=0.3)
    axes[0].set_title("translation")
    axes[1].set_title("rotation")
    if shown:
        axes[1].legend(fontsize=7)
    fig.suptitle("Error versus rejection by confidence")
    fig.tight_layout()
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return path
