"""A bag of binary words over a database's own ORB descriptors: the geometric path's retrieval.

The paper's retrieval (the stage-1 descriptor's nearest neighbour) finds frames that look alike as a whole; where
the database lacks the query's own viewpoint it ranks the frames that see the same surfaces from elsewhere far down
(docs/results.md, "The accurate path"). ORB-SLAM relocalizes with a bag of binary words (DBoW2, Galvez-Lopez
and Tardos 2012), and so does this: a vocabulary tree of ``BRANCHING`` ^ ``LEVELS`` words learnt by k-majority on
the database's descriptors (a capture has no generic vocabulary to download), each frame a tf-idf histogram of
its words, and the score DBoW2's L1 score ``s(a, b) = 1 - |a - b|_1 / 2`` of L1-normalised histograms, which for
non-negative vectors is ``sum_w min(a_w, b_w)`` over the words both hold (an inverted file).

64 x 2 (4,096 words) for a room, 64 x 3 (262,144) from about a thousand frames on (``levels_for``): the choice
of fold a of the development recording (docs/history.md, "How each setting was chosen") and its measurement as the
database grows (docs/benchmarks.md, "The geometric path at scale").
"""

from __future__ import annotations

import concurrent.futures
import dataclasses

import numpy as np

from distillpose_jax.infra.errors import LocalizeError

BRANCHING = 64
LEVELS = 2
SAMPLE = 100_000  # descriptors the vocabulary learns from (a random sample of the database's)
ITERATIONS = 5  # k-majority rounds per node
SEED = 0
CHUNK = 65_536  # descriptors quantized at once: the (CHUNK, branching) uint64 distances stay near 32 MB
NEAREST_ROWS = 16_384  # descriptors compared with a node's centres at once while learning
SAMPLE_PER_WORD = 4  # a deeper tree learns from this many descriptors a word, so that every leaf's parent splits


def sample_size(branching: int, levels: int) -> int:
    """Descriptors a tree of ``branching`` ^ ``levels`` words learns from: ``SAMPLE``, or more for a deep tree."""
    return max(SAMPLE, SAMPLE_PER_WORD * branching ** levels)


def levels_for(n_descriptors: int) -> int:
    """The tree's depth for a database of ``n_descriptors``: ``LEVELS``, and one more where there are enough
    descriptors to learn it (``SAMPLE_PER_WORD`` a word). Why: each query word's inverted list holds a share of
    all frames, so with a fixed vocabulary a query's scoring grows with the database; ``BRANCHING`` times the words
    keeps that share small (docs/benchmarks.md, "The geometric path at scale")."""
    return LEVELS + (n_descriptors >= SAMPLE_PER_WORD * BRANCHING ** (LEVELS + 1))


def _bits(descriptors: np.ndarray) -> np.ndarray:
    return np.unpackbits(np.asarray(descriptors, np.uint8), axis=1).astype(np.float32)


def _nearest(bits: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Index of the Hamming-nearest centre (bits, 0/1 floats) of each row: |c| - 2 b.c (|b| is the row's own), a
    chunk of rows at a time (the (rows, k) products of a whole sample at once are 2-3x slower: memory)."""
    norm = centers.sum(1)[None]
    return np.concatenate([np.argmin(norm - 2.0 * bits[a:a + NEAREST_ROWS] @ centers.T, axis=1)
                           for a in range(0, len(bits), NEAREST_ROWS)] or [np.zeros(0, np.int64)])


def _columns(packed: np.ndarray) -> np.ndarray:
    """(4, M) uint64: packed descriptors (M, 32) uint8 as four contiguous 64-bit columns."""
    return np.ascontiguousarray(np.ascontiguousarray(packed, np.uint8).view(np.uint64).T)


def _children_distances(cols: np.ndarray, level: np.ndarray, kids) -> np.ndarray:
    """(M, k) uint16 exact Hamming distances of descriptors (``cols``, (4, M)) to the children ``level[:, kids]``
    of their nodes (``kids`` (M,) node indices, or ``slice(0, 1)``: the root's, one row for all)."""
    dist = np.bitwise_count(cols[0][:, None] ^ level[0][kids]).astype(np.uint16)
    for w in range(1, 4):  # one column at a time: gathering all four first was 2x slower (cache)
        dist += np.bitwise_count(cols[w][:, None] ^ level[w][kids])
    return dist


def _k_majority(bits: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k binary centres of ``bits`` (n >= k rows): k-means with the bitwise majority as the centre."""
    centers = bits[rng.choice(len(bits), k, replace=False)].copy()
    for _ in range(ITERATIONS):
        a = _nearest(bits, centers)
        # every centre's bit counts in one (k, n) @ (n, 256) product, exact in float32 (integers below 2^24), not k
        # masked means: as fast for a large node, 4-8x faster for a deep tree's thousands of small ones
        one_hot = (a[None, :] == np.arange(k)[:, None]).astype(np.float32)
        count = one_hot.sum(1)
        majority = 2 * (one_hot @ bits) > count[:, None]  # a mean above 0.5 is a count above half
        for j in range(k):
            centers[j] = majority[j] if count[j] else bits[rng.integers(len(bits))]
    return centers


@dataclasses.dataclass
class Vocabulary:
    """``centers[l]``: the ``BRANCHING`` ^ (l + 1) binary centres of level l, packed (uint8, 32 bytes each); the
    children of node n of level l are rows n * k .. n * k + k - 1 of level l + 1."""

    centers: list[np.ndarray]
    branching: int = BRANCHING
    _unpacked: list | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def n_words(self) -> int:
        return self.branching ** len(self.centers)

    @classmethod
    def empty(cls, branching: int = BRANCHING, levels: int = LEVELS) -> "Vocabulary":
        """The vocabulary of a database without descriptors (its images too small or blank for ORB)."""
        return cls([np.zeros((branching ** (level + 1), 32), np.uint8) for level in range(levels)], branching)

    @classmethod
    def train(cls, descriptors: np.ndarray, branching: int = BRANCHING, levels: int = LEVELS, seed: int = SEED) -> "Vocabulary":
        """Learn the tree from (a sample of) ``descriptors`` (M, 32) uint8; a node with fewer descriptors than
        ``branching`` repeats its own centre."""
        rng = np.random.default_rng(seed)
        d = np.asarray(descriptors, np.uint8)
        if len(d) == 0:
            raise ValueError("a vocabulary needs descriptors")
        bits = _bits(d[rng.choice(len(d), min(sample_size(branching, levels), len(d)), replace=False)])
        nodes, centers = [np.arange(len(bits))], []
        for _ in range(levels):
            level, children = np.zeros((len(nodes) * branching, 256), np.float32), []
            for n, idx in enumerate(nodes):
                if len(idx) >= branching:
                    c = _k_majority(bits[idx], branching, rng)
                    a = _nearest(bits[idx], c)
                else:  # too few to split: every child is the parent's majority
                    c = np.repeat((bits[idx].mean(0) > 0.5 if len(idx) else np.zeros(256))[None], branching, 0)
                    a = np.zeros(len(idx), np.int64)
                level[n * branching:(n + 1) * branching] = c
                children += [idx[a == j] for j in range(branching)]
            centers.append(np.packbits(level.astype(np.uint8), axis=1))
            nodes = children
        return cls(centers, branching)

    def words(self, descriptors: np.ndarray, threads: int = 1) -> np.ndarray:
        """The word (leaf) of each descriptor (M,) int32, descending the tree level by level: at each level the
        Hamming-nearest of the node's children (exact popcounts of 64-bit columns; ties to the first child). Each
        level's centres are held as (4, nodes, k) columns, so a descriptor's children are one row gather: about 4x
        faster at 2,000 descriptors than gathering (M, k) indices (docs/benchmarks.md, 2026-12-18). ``threads``: a
        whole database's chunks quantized side by side (numpy's popcounts release the GIL)."""
        d = np.asarray(descriptors, np.uint8).reshape(-1, 32)
        levels = self._level_columns()
        if len(d) > CHUNK:  # a whole database at once: (M, branching) distances a chunk at a time, not all at once
            chunks = [d[i:i + CHUNK] for i in range(0, len(d), CHUNK)]
            with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
                return np.concatenate(list(pool.map(self.words, chunks)))
        cols = _columns(d)
        node = np.zeros(len(d), np.intp)
        for level in levels:
            kids = node if len(level[0]) > 1 else slice(0, 1)  # the root's children: one row for all
            node = node * self.branching + np.argmin(_children_distances(cols, level, kids), axis=1)
        return node.astype(np.int32)

    def top_nodes(self, descriptors: np.ndarray, r: int = 2) -> np.ndarray:
        """(M, r) int64: each descriptor's ``r`` Hamming-nearest first-level nodes, nearest first (ties to the
        lower node: the first is the node ``words`` descends into)."""
        d = np.asarray(descriptors, np.uint8).reshape(-1, 32)
        root = self._level_columns()[0]
        out = np.empty((len(d), r), np.int64)
        for a in range(0, len(d), CHUNK):
            dist = _children_distances(_columns(d[a:a + CHUNK]), root, slice(0, 1))
            out[a:a + CHUNK] = np.argsort(dist, axis=1, kind="stable")[:, :r]
        return out

    def _level_columns(self) -> list[np.ndarray]:
        """Per level the centres' 64-bit columns, (4, nodes of the level above, k), computed once."""
        if self._unpacked is None:
            self._unpacked = [_columns(c).reshape(4, -1, self.branching) for c in self.centers]
        return self._unpacked

    def check(self, where: str) -> None:
        k = self.branching
        for level, c in enumerate(self.centers):
            if c.dtype != np.uint8 or c.shape != (k ** (level + 1), 32):
                raise LocalizeError(f"{where}: vocabulary level {level} must be uint8 ({k ** (level + 1)}, 32), "
                                 f"got {c.dtype} {c.shape}")


@dataclasses.dataclass
class BowIndex:
    """Every database frame as an L1-normalised tf-idf histogram, held as an inverted file: for word w,
    ``frames[ptr[w]:ptr[w+1]]`` hold it with weights ``weights[...]``."""

    idf: np.ndarray
    ptr: np.ndarray
    frames: np.ndarray
    weights: np.ndarray
    n_frames: int

    @classmethod
    def build(cls, words: np.ndarray, offsets: np.ndarray, n_words: int) -> "BowIndex":
        """From every keypoint's word (M,) and the frames' keypoint ``offsets`` (N + 1,)."""
        n = len(offsets) - 1
        frame_of = np.repeat(np.arange(n), np.diff(offsets))
        pair = np.unique(frame_of.astype(np.int64) * n_words + words)  # (frame, word) present
        counts = np.bincount(np.searchsorted(pair, frame_of.astype(np.int64) * n_words + words), minlength=len(pair))
        f, w = pair // n_words, pair % n_words
        df = np.bincount(w, minlength=n_words)
        idf = np.log(max(n, 1) / np.maximum(df, 1)).astype(np.float32)
        tf = counts * idf[w]
        norm = np.bincount(f, weights=tf, minlength=n)
        weight = (tf / np.maximum(norm[f], 1e-12)).astype(np.float32)
        order = np.lexsort((f, w))
        ptr = np.concatenate([[0], np.cumsum(np.bincount(w, minlength=n_words))]).astype(np.int64)
        return cls(idf, ptr, f[order].astype(np.int32), weight[order], n)

    def scores(self, words: np.ndarray) -> np.ndarray:
        """DBoW2's L1 score (N,) of every frame against a query's words (sum of min over shared words)."""
        if len(words) == 0:
            return np.zeros(self.n_frames, np.float32)
        uw, counts = np.unique(words, return_counts=True)
        v = counts * self.idf[uw]
        total = v.sum()
        if total <= 0:
            return np.zeros(self.n_frames, np.float32)
        v = v / total
        lo, hi = self.ptr[uw], self.ptr[uw + 1]
        lengths = hi - lo
        idx = np.repeat(lo - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(lengths.sum())
        shared = np.minimum(self.weights[idx], np.repeat(v, lengths))
        return np.bincount(self.frames[idx], weights=shared, minlength=self.n_frames).astype(np.float32)
