"""How well two depth frames agree once both are placed in the world by their poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from engine.camera import CameraIntrinsics
from engine.transforms import F64, invert_transform, transform_points


@dataclass(frozen=True)
class Agreement:
    """Nearest-neighbour distances (m) from frame A's points that frame B also sees, to B's points."""

    overlap_points: int
    overlap_fraction: float
    median_m: float
    p90_m: float


def cloud_agreement(
    points_world_a: F64,
    intrinsics: CameraIntrinsics,
    depth_b: NDArray[np.float32],
    T_world_camera_b: F64,
    stride: int = 2,
) -> Agreement:
    """Agreement of A's world points (N, 3) with frame B's depth seen from ``T_world_camera_b``.

    Overlap = A's points that project into B's image in front of B and land on a pixel with a
    reading (so B could have seen them); each is compared with its nearest point of B's cloud.
    """
    T_cb_w = invert_transform(T_world_camera_b)
    pc = transform_points(T_cb_w, points_world_a)
    seen = intrinsics.visible(pc, depth_b, 0.05, 100.0, occlusion_tol_m=np.inf, margin_px=0)
    pts_b = transform_points(T_world_camera_b, intrinsics.backproject_image(depth_b, stride))
    a = points_world_a[seen]
    if len(a) == 0 or len(pts_b) == 0:
        return Agreement(0, 0.0, float("nan"), float("nan"))
    d, _ = cKDTree(pts_b).query(a, k=1)
    return Agreement(len(a), len(a) / len(points_world_a), float(np.median(d)), float(np.percentile(d, 90)))
