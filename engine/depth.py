"""Depth image decoding: 16UC1 millimetres and 32FC1 metres to float32 metres.

Decoded depth is float32 (H, W) **planar** depth in metres (z along the optical axis, not ray
length); ``0.0`` means "no reading" (raw 0, NaN, Inf, or outside the valid range).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.errors import DepthError

F32 = NDArray[np.float32]


class DepthEncoding(enum.StrEnum):
    """ROS ``sensor_msgs/Image.encoding`` values the engine decodes."""

    MM_16UC1 = "16UC1"
    M_32FC1 = "32FC1"

    @classmethod
    def parse(cls, value: str | DepthEncoding) -> DepthEncoding:
        try:
            return cls(value)
        except ValueError:
            allowed = ", ".join(e.value for e in cls)
            raise DepthError(f"depth encoding {value!r} unsupported; expected one of: {allowed}") from None


@dataclass(frozen=True)
class DepthRange:
    """Readings outside ``[min_m, max_m]`` are treated as no reading."""

    min_m: float = 0.2
    max_m: float = 8.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_m < self.max_m) or not np.isfinite(self.max_m):
            raise DepthError(f"depth range must satisfy 0 <= min < max < inf, got [{self.min_m}, {self.max_m}]")


def decode_depth(image: NDArray[Any], encoding: str | DepthEncoding, valid: DepthRange = DepthRange()) -> F32:
    """Float32 metres (H, W) from a raw depth image; invalid readings become 0.

    ``16UC1``: uint16 millimetres, 0 = no reading. ``32FC1``: float32 metres, NaN/Inf = no reading.
    """
    enc = DepthEncoding.parse(encoding)
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.size == 0:
        raise DepthError(f"depth image must be 2-D (H, W), got shape {arr.shape}")
    if enc is DepthEncoding.MM_16UC1:
        if arr.dtype != np.uint16:
            raise DepthError(f"16UC1 depth must be uint16 millimetres, got dtype {arr.dtype}")
        metres = arr.astype(np.float32) * np.float32(0.001)
    else:
        if arr.dtype not in (np.float32, np.float64):
            raise DepthError(f"32FC1 depth must be float32 metres, got dtype {arr.dtype}")
        metres = arr.astype(np.float32, copy=True)
        metres[~np.isfinite(metres)] = 0.0
    metres[(metres < valid.min_m) | (metres > valid.max_m)] = 0.0
    return metres


def encode_depth(depth_m: F32, encoding: str | DepthEncoding) -> NDArray[Any]:
    """Raw depth image from float32 metres (0 = no reading): uint16 mm or float32 m with NaN."""
    enc = DepthEncoding.parse(encoding)
    d = np.asarray(depth_m, dtype=np.float32)
    if enc is DepthEncoding.MM_16UC1:
        mm: NDArray[np.uint16] = np.clip(np.rint(d * 1000.0), 0, 65535).astype(np.uint16)
        return mm
    out = d.copy()
    out[out <= 0] = np.nan
    return out
