"""The network's image contract, shared by training and inference: resize, stack, pad.

Inference imports these from here, never the training input pipeline (``data.pipeline``), which re-exports
them for its own use.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from distillpose_jax.data.sevenscenes import Frame, load_color


def resize_for_network(rgb: np.ndarray, size: int) -> np.ndarray:
    """The network's input contract: RGB uint8 resized to (size, size) with INTER_AREA (as cached for training)."""
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def network_images(frames: Sequence[Frame], size: int, store=None) -> np.ndarray:
    """(N, size, size, 3) uint8 network inputs of ``frames``: from ``store`` (the training's memory-mapped
    cache) when it holds that size, else decoded and resized exactly as the cache does."""
    if store is not None and store.size == size:
        return np.asarray(store.images[store.frames_rows(frames)])
    return np.stack([resize_for_network(load_color(f.color_path), size) for f in frames])


def pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` with its last row repeated up to ``n`` rows: every batch gets one fixed shape (one compilation)."""
    x = np.asarray(x)
    return x if len(x) >= n else np.concatenate([x, np.repeat(x[-1:], n - len(x), 0)])
