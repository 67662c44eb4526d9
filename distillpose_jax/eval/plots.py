"""Plots of an evaluation: error CDFs of every row, top-down trajectories. matplotlib is imported lazily."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distillpose_jax import row_names

from distillpose_jax.infra import atomic
from distillpose_jax.data.sevenscenes import Scene
from distillpose_jax.eval.metrics import RowResult



def key_rows(rows: list[RowResult]) -> list[RowResult]:
    """The rows a reader compares, drawn distinctly: the paper's L1 (PL+PA+H), the PnP rows, NN-Net and the
    thumbnail floor; the others are drawn muted."""
    paper = row_names.finetuned("PL+PA+H")
    return [r for r in rows if r.name == paper or ", PnP on " in r.name or r.name in (row_names.THUMBNAIL, row_names.NNNET)]


def log_scale(medians: list[float]) -> bool:
    """Whether rows' median errors differ by more than 20x (the PnP row's against the head's): a linear axis then
    squeezes the best curve against zero."""
    m = [v for v in medians if v > 0]
    return len(m) >= 2 and max(m) / min(m) > 20


def plot_cdfs(rows: list[RowResult], path: Path, units: str = "m") -> Path:
    """The error CDFs of every row: the key rows (``key_rows``) in colour and thick, the others thin and grey; a
    log error axis where rows differ by orders of magnitude; the legend beside the panels, never over them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    key = {id(r) for r in key_rows(rows)}
    colours = iter(plt.get_cmap("tab10").colors)
    pooled, medians = [[], []], [[], []]
    for r in sorted(rows, key=lambda r: id(r) in key):  # the key rows drawn last, on top
        errs = [np.concatenate([v[k] for v in r.raw.values()]) for k in ("e_t", "e_r")]
        style = dict(color=next(colours), lw=2.0, label=r.name, zorder=3) if id(r) in key else \
            dict(color="0.7", lw=0.8, label=None, zorder=2)
        for ax, e, acc, med in zip(axes, errs, pooled, medians):
            s = np.sort(e)
            acc.append(s)
            med.append(float(np.median(s)) if len(s) else 0.0)
            ax.plot(s, np.arange(1, len(s) + 1) / len(s), **style)
    for ax, acc, med in zip(axes, pooled, medians):  # a few huge outliers (NN-Net) would squash every curve
        top = float(np.quantile(np.concatenate(acc), 0.98)) * 1.05 if acc else 1.0
        top = top if top > 0 else 1.0  # every error zero (a panel of exact rotations)
        if log_scale(med):
            low = max(min(np.quantile(a, 0.02) for a in acc if len(a)), 1e-4 * top)
            ax.set_xscale("log")
            ax.set_xlim(low, top)
        else:
            ax.set_xlim(0, top)
    unit = "m" if units == "m" else "the capture's units"
    axes[0].set_xlabel(f"translation error ({unit})")
    axes[1].set_xlabel("rotation error (deg)")
    for ax in axes:
        ax.set_ylabel("fraction of queries")
        ax.grid(alpha=0.3, which="both")
    if key:
        axes[0].plot([], [], color="0.7", lw=0.8, label="the other rows")
        fig.legend(*axes[0].get_legend_handles_labels(), loc="center right", fontsize=8, framealpha=0.9)
    fig.suptitle("Error CDFs (x axis to the 98th percentile of all rows)")
    fig.tight_layout(rect=(0, 0, 0.72 if key else 1, 1))
    atomic.savefig(fig, path, dpi=110)
    plt.close(fig)
    return path


def trajectory_rows(rows: list[RowResult]) -> list[RowResult]:
    """The rows a trajectory shows: the paper's L1 (PL+PA+H) (else the first learned row) and the first PnP row."""
    paper = row_names.finetuned("PL+PA+H")
    learned = ([r for r in rows if r.name == paper] or [r for r in rows if r.kind == "distilled"]
               or [r for r in rows if r.kind != "thumbnail"] or rows)
    pnp = [r for r in rows if ", PnP on " in r.name]
    return learned[:1] + [r for r in pnp[:1] if r is not learned[0]]


def walk_segments(points: np.ndarray) -> list[np.ndarray]:
    """The test frames' ground truth as pieces of walk: consecutive frames joined only where their step is at most
    3x the median step (frames sampled every N-th photo of an orbit would zig-zag across it otherwise)."""
    if len(points) < 2:
        return [points]
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    breaks = np.flatnonzero(steps > 3 * max(float(np.median(steps)), 1e-12)) + 1
    return np.split(points, breaks)


def plot_trajectories(rows, scenes: dict[str, Scene], out_dir: Path) -> list[Path]:
    """Top-down view per scene (the two main axes of the training camera centres): the database cameras, the test
    frames' ground truth (``walk_segments``), the retrieved neighbours and each row's predictions (``rows``: one
    ``RowResult`` or several, ``trajectory_rows``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [rows] if isinstance(rows, RowResult) else list(rows)
    paths = []
    for sname, raw in rows[0].raw.items():
        train = np.stack([f.t for f in scenes[sname].train])
        mean = train.mean(0)
        _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
        proj = lambda x: (x - mean) @ vt[:2].T  # noqa: E731
        fig, ax = plt.subplots(figsize=(9, 5))
        ax.plot(*proj(train).T, ".", color="0.8", ms=2, label="database (train)")
        seqs = raw.get("sequence", np.zeros(len(raw["t_true"]), int))
        first = True
        for seq in dict.fromkeys(seqs.tolist()):  # never joined across sequences
            for piece in walk_segments(raw["t_true"][seqs == seq]):
                ax.plot(*proj(piece).T, ".-", color="k", lw=1, ms=3, label="ground truth (test frames)" if first else None)
                first = False
        ax.plot(*proj(raw["t_nn"]).T, "x", color="tab:orange", ms=4, label="retrieved neighbour")
        for r, colour in zip(rows, ("tab:blue", "tab:red")):
            if sname in r.raw:
                ax.plot(*proj(r.raw[sname]["t_hat"]).T, ".", color=colour, ms=4, label=f"predicted ({r.name})")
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
