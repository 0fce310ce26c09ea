"""A small exact box-world renderer for tests and benchmarks (the full simulator is separate).

Boxes (optionally yawed) stand on a floor plane ``z = 0``; rendering casts one ray per pixel and
returns planar depth (float32 metres, 0 = nothing hit) and per-pixel instance ids (0 = background).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.detections import Detections
from engine.transforms import F64, T_LINK_OPTICAL, transform_from_xyz_rpy


@dataclass(frozen=True)
class Box:
    """A box: ``centre`` (x, y, z) map metres, ``size`` (lx, ly, lz) metres, ``yaw`` radians.

    ``instance_id`` 0 marks structure (walls) that is rendered but never detected.
    """

    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    class_name: str = ""
    instance_id: int = 0


def render(
    boxes: Sequence[Box], intrinsics: CameraIntrinsics, T_map_camera: F64, floor: bool = True
) -> tuple[NDArray[np.float32], NDArray[np.int32]]:
    """Planar depth (H, W) float32 metres and instance ids (H, W) int32 seen from ``T_map_camera``."""
    xn, yn = intrinsics.ray_maps()
    d_cam = np.stack([xn.ravel(), yn.ravel(), np.ones(xn.size, np.float32)], axis=1).astype(np.float64)
    R, o = T_map_camera[:3, :3], T_map_camera[:3, 3]
    D = d_cam @ R.T  # ray directions in map; the ray parameter t is the planar depth
    best = np.full(len(D), np.inf)
    ids = np.zeros(len(D), np.int32)
    if floor:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / D[:, 2]
        hit = (D[:, 2] < 0) & (t > 0)
        best[hit] = t[hit]
    for box in boxes:
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        Rb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        ob = Rb.T @ (o - np.asarray(box.centre))
        Db = D @ Rb
        h = np.asarray(box.size) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - ob) / Db
            t2 = (h - ob) / Db
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        t = np.where(tmin > 0, tmin, tmax)
        hit = (tmax >= np.maximum(tmin, 0)) & (t > 0) & (t < best)
        best[hit] = t[hit]
        ids[hit] = box.instance_id
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32).reshape(intrinsics.height, intrinsics.width)
    return depth, ids.reshape(intrinsics.height, intrinsics.width)


def oracle_detections(
    instance_ids: NDArray[np.int32], boxes: Sequence[Box], score: float = 0.9, min_pixels: int = 50
) -> Detections:
    """Ground-truth detections: one mask per detectable box with at least ``min_pixels`` pixels."""
    names, masks = [], []
    for box in boxes:
        if box.instance_id == 0 or not box.class_name:
            continue
        m = instance_ids == box.instance_id
        if np.count_nonzero(m) >= min_pixels:
            names.append(box.class_name)
            masks.append(m)
    if not masks:
        return Detections.empty(*instance_ids.shape)
    return Detections.from_masks(names, np.full(len(masks), score, np.float32), np.stack(masks))


def camera_pose(x: float, y: float, yaw: float, height: float = 1.1, pitch: float = 0.15) -> F64:
    """``T_map_camera`` (optical frame) of a camera at (x, y, height) looking along ``yaw``, pitched down."""
    T_map_link = transform_from_xyz_rpy(x, y, height, 0.0, pitch, yaw)
    out: F64 = T_map_link @ T_LINK_OPTICAL
    return out
