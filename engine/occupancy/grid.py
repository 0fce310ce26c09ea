"""A log-odds 2D occupancy grid built from depth frames, growing as the robot explores.

Per frame (all vectorised): back-project a strided subset of the depth pixels into ``map``;
points whose height lies in ``[z_min_m, z_max_m]`` (above the floor, below the robot's top) mark
their cells occupied; each ray from the camera marks the cells it crosses free up to its end (or up
to where it leaves the height band). Rays are grouped in bearing bins of ``bin_rad`` and each bin is
traced once, to the nearest obstacle in it, so the cost is bins x range, not pixels x range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.errors import InputError
from engine.occupancy.mapio import OCCUPIED, UNKNOWN, OccupancyMap
from engine.transforms import F64, as_transform


@dataclass(frozen=True)
class GridConfig:
    resolution: float = 0.05
    z_min_m: float = 0.10
    """Points below this height are floor: they prove free space but are not obstacles."""
    z_max_m: float = 1.80
    max_range_m: float = 5.0
    """Depth beyond this is too noisy to mark cells (rays are still cleared up to it)."""
    stride: int = 4
    bin_rad: float = math.radians(0.25)
    hit_logodds: float = 0.85
    miss_logodds: float = 0.4
    clamp_logodds: float = 4.0
    grow_m: float = 4.0
    """The grid grows in chunks of this many metres when points fall outside it."""
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196

    def __post_init__(self) -> None:
        if self.resolution <= 0 or self.stride < 1 or self.bin_rad <= 0 or self.max_range_m <= 0:
            raise InputError(f"invalid GridConfig: {self}")
        if not self.z_min_m < self.z_max_m:
            raise InputError(f"need z_min_m < z_max_m, got {self.z_min_m}, {self.z_max_m}")


class LogOddsGrid:
    """Occupancy in log-odds, ``logodds`` float32 (rows, cols); row 0 at ``origin_xy``'s y."""

    def __init__(self, config: GridConfig | None = None) -> None:
        self.config = config or GridConfig()
        self.origin_xy = (0.0, 0.0)
        self.logodds = np.zeros((0, 0), np.float32)
        self.touched = np.zeros((0, 0), bool)
        self.frames = 0

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.logodds.shape[0]), int(self.logodds.shape[1]))

    def _ensure(self, xmin: float, ymin: float, xmax: float, ymax: float) -> None:
        res, grow = self.config.resolution, self.config.grow_m
        rows, cols = self.shape
        if rows == 0:
            ox = math.floor((xmin - grow / 2) / grow) * grow
            oy = math.floor((ymin - grow / 2) / grow) * grow
            x1 = math.ceil((xmax + grow / 2) / grow) * grow
            y1 = math.ceil((ymax + grow / 2) / grow) * grow
            self.origin_xy = (ox, oy)
            shape = (round((y1 - oy) / res), round((x1 - ox) / res))
            self.logodds = np.zeros(shape, np.float32)
            self.touched = np.zeros(shape, bool)
            return
        ox, oy = self.origin_xy
        cur_x1, cur_y1 = ox + cols * res, oy + rows * res
        nx0 = ox if xmin >= ox else ox - math.ceil((ox - xmin) / grow) * grow
        ny0 = oy if ymin >= oy else oy - math.ceil((oy - ymin) / grow) * grow
        nx1 = cur_x1 if xmax < cur_x1 else cur_x1 + math.ceil((xmax - cur_x1 + res) / grow) * grow
        ny1 = cur_y1 if ymax < cur_y1 else cur_y1 + math.ceil((ymax - cur_y1 + res) / grow) * grow
        if (nx0, ny0, nx1, ny1) == (ox, oy, cur_x1, cur_y1):
            return
        left, bottom = round((ox - nx0) / res), round((oy - ny0) / res)
        shape = (round((ny1 - ny0) / res), round((nx1 - nx0) / res))
        lo = np.zeros(shape, np.float32)
        to = np.zeros(shape, bool)
        lo[bottom : bottom + rows, left : left + cols] = self.logodds
        to[bottom : bottom + rows, left : left + cols] = self.touched
        self.logodds, self.touched, self.origin_xy = lo, to, (nx0, ny0)

    def integrate(self, depth_m: NDArray[np.float32], intrinsics: CameraIntrinsics, T_map_camera: F64) -> None:
        """Update the grid from one decoded depth frame seen from ``T_map_camera``."""
        cfg = self.config
        T = as_transform(T_map_camera, "T_map_camera")
        pc = intrinsics.backproject_image(depth_m, cfg.stride)
        self.frames += 1
        if len(pc) == 0:
            return
        pm = pc @ T[:3, :3].T + T[:3, 3]
        cam = T[:3, 3]
        dx, dy = pm[:, 0] - cam[0], pm[:, 1] - cam[1]
        rng = np.hypot(dx, dy)
        z = pm[:, 2]
        # Fraction of each ray (in 2D) that is known empty: the whole ray if it ends in the band or
        # on the floor, up to where it leaves the band if it goes over it.
        frac = np.ones(len(z))
        over = z > cfg.z_max_m
        dz = z - cam[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac[over] = np.clip((cfg.z_max_m - cam[2]) / dz[over], 0.0, 1.0)
        obstacle = (z >= cfg.z_min_m) & (z <= cfg.z_max_m) & (rng <= cfg.max_range_m)
        free_len = np.minimum(rng * frac, cfg.max_range_m)
        # Per bearing bin: free up to the nearest obstacle, else up to the longest free ray.
        bins = np.floor(np.arctan2(dy, dx) / cfg.bin_rad).astype(np.int64)
        ub, inv = np.unique(bins, return_inverse=True)
        reach = np.zeros(len(ub))
        np.maximum.at(reach, inv, np.where(obstacle, 0.0, free_len))
        nearest = np.full(len(ub), np.inf)
        np.minimum.at(nearest, inv, np.where(obstacle, rng, np.inf))
        length = np.where(np.isfinite(nearest), nearest - cfg.resolution, reach)
        ang = (ub + 0.5) * cfg.bin_rad
        step = cfg.resolution / 2
        n = np.maximum((length / step).astype(np.int64), 0)
        total = int(n.sum())
        obs_xy = pm[obstacle, :2]
        ends = np.stack([cam[0] + np.cos(ang) * np.maximum(length, 0), cam[1] + np.sin(ang) * np.maximum(length, 0)], 1)
        allx = np.concatenate(([cam[0]], ends[:, 0], obs_xy[:, 0]))
        ally = np.concatenate(([cam[1]], ends[:, 1], obs_xy[:, 1]))
        self._ensure(float(allx.min()), float(ally.min()), float(allx.max()), float(ally.max()))
        if total:
            ray = np.repeat(np.arange(len(ub)), n)
            first = np.repeat(np.cumsum(n) - n, n)
            s = (np.arange(total) - first + 0.5) * step
            fx = cam[0] + np.cos(ang[ray]) * s
            fy = cam[1] + np.sin(ang[ray]) * s
            self._add(fx, fy, -cfg.miss_logodds)
        if len(obs_xy):
            self._add(obs_xy[:, 0], obs_xy[:, 1], cfg.hit_logodds)

    def _add(self, x: NDArray[np.float64], y: NDArray[np.float64], delta: float) -> None:
        res = self.config.resolution
        ox, oy = self.origin_xy
        rows, cols = self.shape
        c = np.floor((x - ox) / res).astype(np.int64)
        r = np.floor((y - oy) / res).astype(np.int64)
        ok = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        flat = np.unique(r[ok] * cols + c[ok])
        lo = self.logodds.reshape(-1)
        lim = self.config.clamp_logodds
        lo[flat] = np.clip(lo[flat] + delta, -lim, lim)
        self.touched.reshape(-1)[flat] = True

    def probability(self) -> NDArray[np.float32]:
        """Occupancy probability per cell (0.5 where nothing is known)."""
        return np.asarray(1.0 / (1.0 + np.exp(-self.logodds)), dtype=np.float32)

    def to_occupancy_map(self) -> OccupancyMap:
        """A ROS-ordered map: -1 never observed, else rint(100 p) (0 free ... 100 occupied)."""
        p = self.probability()
        data = np.rint(p * OCCUPIED).astype(np.int8)
        data[~self.touched] = UNKNOWN
        cfg = self.config
        return OccupancyMap(
            data,
            cfg.resolution,
            (self.origin_xy[0], self.origin_xy[1], 0.0),
            cfg.occupied_thresh,
            cfg.free_thresh,
        )
