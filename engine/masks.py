"""Instance masks on the wire: run-length encoding and polygons.

RLE here is uncompressed and row-major: ``counts`` alternate runs of False and True pixels over the
mask flattened row by row, starting with a (possibly empty) False run, summing to ``H * W``. It is
lossless; a 640x480 mask of a typical object is a few dozen runs.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.errors import InputError


def rle_encode(mask: NDArray[np.bool_]) -> list[int]:
    """Row-major runs of one (H, W) bool mask, starting with False."""
    flat = np.ascontiguousarray(mask, dtype=bool).reshape(-1)
    if flat.size == 0:
        return [0]
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    runs = np.diff(bounds).tolist()
    return [0, *runs] if flat[0] else runs


def rle_decode(counts: Sequence[int] | NDArray[np.integer], height: int, width: int) -> NDArray[np.bool_]:
    """The (H, W) mask of :func:`rle_encode`'s runs; the runs must cover the image exactly."""
    raw = np.asarray(counts)
    if raw.size == 0 or raw.dtype.kind not in "iu":
        raise InputError("mask RLE: counts must be a non-empty list of non-negative integer run lengths")
    runs = raw.astype(np.int64).reshape(-1)
    pixels = height * width
    # Each run checked on its own first, so that the sum cannot wrap around and nothing is allocated for
    # runs that do not fit the image.
    if runs.size > pixels + 1 or np.any(runs < 0) or np.any(runs > pixels):
        raise InputError(
            f"mask RLE: {runs.size} runs, each must be a non-negative length of at most the image's "
            f"{height}x{width}={pixels} pixels"
        )
    total = int(runs.sum())
    if total != height * width:
        raise InputError(f"mask RLE: runs cover {total} pixels, the image has {height}x{width}={height * width}")
    values = np.zeros(runs.size, dtype=bool)
    values[1::2] = True
    return np.repeat(values, runs).reshape(height, width)


def polygon_mask(polygons: Sequence[ArrayLike], height: int, width: int) -> NDArray[np.bool_]:
    """Fill polygons (each (K, 2) pixel x, y with K >= 3) into an (H, W) mask."""
    canvas = np.zeros((height, width), np.uint8)
    rings = []
    for i, poly in enumerate(polygons):
        p = np.asarray(poly, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.all(np.isfinite(p)):
            raise InputError(f"mask polygon {i}: expected (K>=3, 2) finite pixel coordinates, got shape {p.shape}")
        rings.append(np.round(p).astype(np.int32))
    cv2.fillPoly(canvas, rings, 1)
    return canvas.astype(bool)
