"""Footprints: rotated rectangles in the map's x-y plane (what the 2D map draws for a landmark).

``yaw`` is the direction of the long side (``length >= width``), radians in (-pi/2, pi/2].
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.errors import InputError

F64 = NDArray[np.float64]

# Overlap tests treat thinner sides as this thick: a door seen head-on is a line in x-y.
MIN_SIDE_FOR_OVERLAP_M = 0.05


@dataclass(frozen=True)
class Footprint:
    """A rotated rectangle: centre ``(cx, cy)`` metres, ``length >= width`` metres, ``yaw`` radians."""

    cx: float
    cy: float
    length: float
    width: float
    yaw: float

    @classmethod
    def from_points_xy(cls, xy: ArrayLike) -> Footprint:
        """The true minimum-area rectangle around points (N, 2) (``cv2.minAreaRect`` on their hull)."""
        pts = np.ascontiguousarray(xy, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
            raise InputError(f"footprint needs points of shape (N, 2), N >= 1, got {pts.shape}")
        (cx, cy), (w, h), angle = cv2.minAreaRect(pts)
        return cls.from_cv(float(cx), float(cy), float(w), float(h), float(angle))

    @classmethod
    def from_cv(cls, cx: float, cy: float, w: float, h: float, angle_deg: float) -> Footprint:
        """From OpenCV's ``RotatedRect`` (side ``w`` along ``angle_deg``)."""
        yaw = math.radians(angle_deg)
        length, width = w, h
        if h > w:
            length, width = h, w
            yaw += math.pi / 2
        return cls(cx, cy, length, width, _wrap_half_pi(yaw))

    @property
    def area(self) -> float:
        return self.length * self.width

    @property
    def centre(self) -> F64:
        return np.array([self.cx, self.cy])

    @functools.cached_property
    def _corners(self) -> F64:
        return self.corners()

    def corners(self) -> F64:
        """The four corners (4, 2), counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        R = np.array([[c, -s], [s, c]])
        out: F64 = local @ R.T + self.centre
        return out

    def _padded_corners(self, min_side: float) -> list[tuple[float, float]]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hl, hw = max(self.length, min_side) / 2, max(self.width, min_side) / 2
        return [
            (self.cx + c * x - s * y, self.cy + s * x + c * y) for x, y in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
        ]

    def intersection_area(self, other: Footprint, min_side: float = MIN_SIDE_FOR_OVERLAP_M) -> float:
        """Area (m^2) shared with ``other``; sides thinner than ``min_side`` count as ``min_side``."""
        reach = (max(self.length, min_side) + max(other.length, min_side)) / 2
        if abs(self.cx - other.cx) > reach or abs(self.cy - other.cy) > reach:
            return 0.0
        # Sutherland-Hodgman clipping of two convex quadrilaterals (cv2.rotatedRectangleIntersection
        # misreports coincident edges, e.g. two equal rectangles).
        poly = self._padded_corners(min_side)
        clip = other._padded_corners(min_side)
        for i in range(4):
            ax, ay = clip[i]
            bx, by = clip[(i + 1) % 4]
            ex, ey = bx - ax, by - ay
            out: list[tuple[float, float]] = []
            n = len(poly)
            for k in range(n):
                px, py = poly[k]
                qx, qy = poly[(k + 1) % n]
                sp = ex * (py - ay) - ey * (px - ax)
                sq = ex * (qy - ay) - ey * (qx - ax)
                if sp >= 0:
                    out.append((px, py))
                if (sp >= 0) != (sq >= 0):
                    t = sp / (sp - sq)
                    out.append((px + t * (qx - px), py + t * (qy - py)))
            poly = out
            if len(poly) < 3:
                return 0.0
        area = 0.0
        for k in range(len(poly)):
            x0, y0 = poly[k]
            x1, y1 = poly[(k + 1) % len(poly)]
            area += x0 * y1 - x1 * y0
        return abs(area) / 2

    def padded_area(self, min_side: float = MIN_SIDE_FOR_OVERLAP_M) -> float:
        return max(self.length, min_side) * max(self.width, min_side)

    def iou(self, other: Footprint, min_side: float = MIN_SIDE_FOR_OVERLAP_M) -> float:
        """Intersection over union of the two rectangles (thin sides padded to ``min_side``)."""
        inter = self.intersection_area(other, min_side)
        if inter <= 0.0:
            return 0.0
        return inter / (self.padded_area(min_side) + other.padded_area(min_side) - inter)

    def io_min(self, other: Footprint, min_side: float = MIN_SIDE_FOR_OVERLAP_M) -> float:
        """Intersection over the smaller rectangle's area: 1 when one lies inside the other."""
        inter = self.intersection_area(other, min_side)
        if inter <= 0.0:
            return 0.0
        return inter / min(self.padded_area(min_side), other.padded_area(min_side))

    def contains(self, xy: ArrayLike) -> NDArray[np.bool_]:
        """Which points (N, 2) lie inside the rectangle."""
        p = np.atleast_2d(np.asarray(xy, dtype=np.float64)) - self.centre
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        along = p[:, 0] * c + p[:, 1] * s
        across = -p[:, 0] * s + p[:, 1] * c
        return np.asarray((np.abs(along) <= self.length / 2 + 1e-9) & (np.abs(across) <= self.width / 2 + 1e-9))


def _wrap_half_pi(yaw: float) -> float:
    """Wrap an undirected axis angle into (-pi/2, pi/2]."""
    y = math.fmod(yaw, math.pi)
    if y > math.pi / 2:
        y -= math.pi
    elif y <= -math.pi / 2:
        y += math.pi
    return y
