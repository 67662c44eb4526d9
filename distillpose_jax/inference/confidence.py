"""Per-query confidence: how far a query's descriptor lies from the database, against the database's own spread.

The pose head of a small model behaves like an absolute pose regressor: on the frames it was trained on it
is accurate (about 4 cm on the RedKitchen folds), on views it has not seen its error grows with how far the
query's descriptor lies from every database descriptor (correlation +0.8 between the neighbour's descriptor
distance and the head's error on unseen folds; docs/results.md, "Unseen frames"). The head's own errors on
training frames cannot calibrate it (they are in-sample), but the distances can: each database entry is
used as a pseudo-query against the other entries, leaving out its temporal neighbours in its own sequence
(``window`` entries either side) so that it is not matched to an almost identical frame.

``confidence(d) = fraction of those pseudo-query distances >= d``: about uniform in [0, 1] for a query like the
database's own frames, near 0 for a query farther from the database than any of them. It is computed in
the same jitted pass as the pose (a sorted array and one ``searchsorted``), needs no labels and no queries.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

DEFAULT_WINDOW = 30  # entries either side left out (7-Scenes records at 30 Hz: one second of video)


def sequence_groups(names) -> np.ndarray:
    """Group id per database entry: the folder part of its name (``/seq-01/frame-000000.color.png`` -> seq-01),
    so entries of one recorded sequence share a group; names without a folder are one group."""
    folders = [str(n).rsplit("/", 1)[0] if "/" in str(n) else "" for n in names]
    ids = {f: i for i, f in enumerate(dict.fromkeys(folders))}
    return np.array([ids[f] for f in folders], np.int64)


def calibration_distances(descriptors, groups=None, window: int = DEFAULT_WINDOW, chunk: int = 2048) -> np.ndarray:
    """Sorted nearest-neighbour distances of every entry to the entries outside its temporal window.

    Entry i's candidates exclude itself and the entries of its group whose position (order within the
    group, as stored) differs by at most ``window``. Entries with no candidate left are dropped. Computed in
    blocks of ``chunk`` rows (memory ``chunk x N``), float64.
    """
    d = np.asarray(descriptors, np.float64)
    n = len(d)
    groups = np.zeros(n, np.int64) if groups is None else np.asarray(groups, np.int64)
    if groups.shape != (n,):
        raise ValueError(f"groups has shape {groups.shape}, expected ({n},)")
    pos = np.zeros(n, np.int64)  # position within the group
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        pos[idx] = np.arange(len(idx))
    sq = np.sum(d * d, 1)
    out = []
    for s in range(0, n, chunk):
        e = min(s + chunk, n)
        d2 = sq[s:e, None] - 2.0 * d[s:e] @ d.T + sq[None]
        near = (groups[s:e, None] == groups[None]) & (np.abs(pos[s:e, None] - pos[None]) <= window)
        d2 = np.where(near, np.inf, d2)
        best = d2.min(1)
        out.append(np.sqrt(np.maximum(best[np.isfinite(best)], 0.0)))
    return np.sort(np.concatenate(out)) if out else np.zeros(0)


def calibrated_entries(groups, window: int = DEFAULT_WINDOW) -> int:
    """How many entries ``calibration_distances`` keeps for these groups: those with a candidate outside their
    temporal window (another group, or a position in their own more than ``window`` away). What a database's
    stored calibration must hold, known from its names alone."""
    groups = np.asarray(groups, np.int64)
    n, kept = len(groups), 0
    for g in np.unique(groups):
        size = int(np.sum(groups == g))
        if size < n:  # other groups exist: every entry has a candidate
            kept += size
        else:  # one group: entry p has one where some position differs by more than the window
            kept += int(np.sum(np.maximum(np.arange(size), size - 1 - np.arange(size)) > window))
    return kept


def confidence(distance, calibration):
    """Fraction of ``calibration`` distances (sorted, ascending) at or above ``distance``: in [0, 1], jittable.

    An empty calibration gives 0 (no evidence that any query is like the database)."""
    cal = jnp.asarray(calibration)
    n = cal.shape[0]
    if n == 0:
        return jnp.zeros(jnp.shape(distance), jnp.float32)
    below = jnp.searchsorted(cal, jnp.asarray(distance, cal.dtype), side="left")
    return (1.0 - below / n).astype(jnp.float32)


MIN_CALIBRATION = 30  # fewer database frames than this: the confidence still ranks queries, its values say little


def calibration_note(n_frames: int) -> str | None:
    """The line to print where a database is too small for the confidence's values to mean much."""
    if n_frames >= MIN_CALIBRATION:
        return None
    return (f"note: the confidence is calibrated on only {n_frames} database frames (under {MIN_CALIBRATION}): it "
            "still ranks queries, but its values (often all near 0 or 1) say little")
