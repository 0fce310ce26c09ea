"""How well depth frames agree once placed in the world by their poses: two frames (``cloud_agreement``) and a
whole posed RGB-D sequence with the occupancy grid it builds (``check_rgbd_sequence``, ``semmap rgbd``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from engine.camera import CameraIntrinsics
from engine.errors import InputError
from engine.occupancy import GridConfig, LogOddsGrid, OccupancyMap
from engine.transforms import F64, invert_transform, transform_from_xyz_rpy, transform_points

if TYPE_CHECKING:
    from engine.io.open3d import RGBDFrame

UP_AXES = {"z": (0.0, 0.0), "y": (math.pi / 2, 0.0), "-y": (-math.pi / 2, 0.0)}
"""The world axis that points up (Open3D/Redwood: y; ROS: z) -> (roll, pitch) turning it into the map's +z."""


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


@dataclass(frozen=True)
class SequenceCheck:
    """A posed RGB-D sequence in the map frame (z up, floor at z = 0): consecutive-frame agreement and the
    occupancy grid its depth builds."""

    floor_z: float
    """Height of the floor in the levelled world frame, metres (subtracted from every pose)."""
    pairs: list[Agreement]
    """``pairs[i]``: frame i's points against frame i + 1's depth."""
    occupancy: OccupancyMap
    """The log-odds grid of every frame's depth, as a map_server map."""


def check_rgbd_sequence(
    intrinsics: CameraIntrinsics,
    frames: Sequence[RGBDFrame],
    up: str = "y",
    floor_z: float | None = None,
    resolution: float = 0.05,
    max_range_m: float = 6.0,
    progress: Callable[[int], None] | None = None,
) -> SequenceCheck:
    """Level the frames' world (``up``: its axis that points up, a key of ``UP_AXES``), put the floor at z = 0
    (``floor_z`` in the levelled world, default: the 1st percentile of every point's height), compare each frame
    with the next, and integrate every frame into a log-odds grid of ``resolution`` metres; ``progress(k)`` after
    the k-th frame is integrated."""
    if up not in UP_AXES:
        raise InputError(f"up must be one of {', '.join(UP_AXES)}, got {up!r}")
    roll, pitch = UP_AXES[up]
    T_map_world = transform_from_xyz_rpy(0, 0, 0, roll, pitch, 0.0)
    poses = [T_map_world @ f.T_world_camera for f in frames]
    clouds = [
        transform_points(T, intrinsics.backproject_image(f.depth_m, 4)) for T, f in zip(poses, frames, strict=True)
    ]
    floor = float(np.percentile(np.concatenate(clouds)[:, 2], 1)) if floor_z is None else floor_z
    shift = np.eye(4)
    shift[2, 3] = -floor
    poses = [shift @ T for T in poses]
    clouds = [c - [0.0, 0.0, floor] for c in clouds]
    pairs = [
        cloud_agreement(clouds[i], intrinsics, frames[i + 1].depth_m, poses[i + 1]) for i in range(len(frames) - 1)
    ]
    grid = LogOddsGrid(GridConfig(resolution=resolution, max_range_m=max_range_m))
    for k, (T, f) in enumerate(zip(poses, frames, strict=True)):
        grid.integrate(f.depth_m, intrinsics, T)
        if progress is not None:
            progress(k + 1)
    return SequenceCheck(floor_z=floor, pairs=pairs, occupancy=grid.to_occupancy_map())
