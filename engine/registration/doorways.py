"""Doorways in an occupancy map: where a door landmark belongs.

A door is an opening in a wall. A detector often sees only part of it, and the fused points of an
open door then lie on one jamb, on a jamb and the wall beside it, or on the leaf swung into the room:
the landmark sits 0.5-0.7 m from the doorway's centre (``semmap eval --errors`` calls these
"misplaced"). The building's occupancy map shows the doorway itself: a run of free cells in a wall
line, between two stretches of wall.

:class:`Doorways` finds, for a door landmark's footprint, the doorway it touches:

1. scan straight lines through the landmark's neighbourhood, every ``angle_step_deg`` and every
   cell of offset up to ``offset_m`` to either side of its centre; along each, mark the samples
   whose cell is occupied. The wall is the direction with the most occupied line (found on a coarser
   set of lines first); only lines within ``wall_tolerance_deg`` of it, and at least ``wall_fraction``
   as occupied as the best one, go on: the wall's core, not a line past objects standing in front of
   it, nor one along its face, where a closed door's recess shows as a gap;
2. a doorway on a line is a non-occupied run of ``min_width_m`` to ``max_width_m`` with wall on both
   sides: at least ``flank_fraction`` of the ``flank_m`` before and after it occupied (a line across a
   wall, or past a row of bins, has no such flanks);
3. keep the runs whose centre lies within ``max_shift_m`` of the landmark's centre and whose segment
   the landmark's footprint comes within ``touch_m`` of;
4. the same doorway shows up on many nearby lines: group the runs by centre (``group_m``) and take the
   largest group; the doorway is its median centre and width, and the mean of its directions.

A closed door shows no gap through the wall (its leaf is occupied), so its landmark keeps its own
footprint, as do doors where the map has none (unknown cells count as not occupied, so an unmapped
doorway can count as open: the flanks must still be wall). Everything runs on a numpy grid, a few
milliseconds per call; the registrar looks a door up again only once its footprint has moved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.errors import InputError
from engine.footprint import Footprint, _wrap_half_pi
from engine.occupancy.mapio import OccupancyMap


@dataclass(frozen=True)
class DoorwayConfig:
    min_width_m: float = 0.6
    max_width_m: float = 2.0
    flank_m: float = 0.3
    flank_fraction: float = 0.8
    max_shift_m: float = 0.9
    """A doorway further than this from the landmark's centre is another door."""
    touch_m: float = 0.15
    """The landmark's footprint must come this close to the doorway's segment (jamb, leaf, frame)."""
    offset_m: float = 0.8
    """Lines are scanned up to this far to either side of the landmark's centre (a swung leaf's points
    lie up to a door's width from the wall)."""
    angle_step_deg: float = 3.0
    wall_tolerance_deg: float = 6.0
    """Lines within this angle of the wall's direction (the most occupied one) are scanned for gaps."""
    wall_fraction: float = 0.9
    """... and only those at least this fraction as occupied as the most occupied line. (0.5 also took the
    recess of a closed door in the wall's faces for a doorway: its centre 5-10 cm off, its length short.)"""
    group_m: float = 0.2

    def __post_init__(self) -> None:
        if not 0 < self.min_width_m < self.max_width_m:
            raise InputError(f"need 0 < min_width_m < max_width_m, got {self.min_width_m}, {self.max_width_m}")
        if min(self.flank_m, self.max_shift_m, self.offset_m, self.angle_step_deg, self.group_m) <= 0 or not (
            0 <= self.wall_tolerance_deg < 90
        ):
            raise InputError(f"DoorwayConfig distances and steps must be positive: {self}")
        if not 0 < self.flank_fraction <= 1 or not 0 < self.wall_fraction <= 1 or self.touch_m < 0:
            raise InputError(f"invalid DoorwayConfig: {self}")


class Doorways:
    """Doorway lookups on one occupancy map (the map is read once; it does not change underneath)."""

    def __init__(self, grid: OccupancyMap, config: DoorwayConfig | None = None) -> None:
        self.config = cfg = config or DoorwayConfig()
        self.grid = grid
        self._occupied = grid.occupied_mask()
        res = grid.resolution
        self._step = res
        self._thetas = np.deg2rad(np.arange(0.0, 180.0, cfg.angle_step_deg))
        self._offsets = np.arange(-cfg.offset_m, cfg.offset_m + 1e-9, res)
        reach = cfg.max_shift_m + cfg.max_width_m / 2 + cfg.flank_m + res
        self._s = np.arange(-reach, reach + 1e-9, self._step)
        self._flank_n = max(1, round(cfg.flank_m / self._step))
        self._wall_dist: NDArray[np.float32] | None = None
        self._has_walls = False

    def wall_distance(self, fp: Footprint) -> float | None:
        """Metres from the footprint (its centre and corners) to the nearest occupied cell of the map; None where
        the map cannot tell: it has no occupied cell, or the footprint lies wholly outside it (a partial map)."""
        if self._wall_dist is None:
            free = (~self._occupied).astype(np.uint8)
            self._has_walls = not free.all()
            self._wall_dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * np.float32(
                self.grid.resolution
            )
        if not self._has_walls:
            return None
        pts = np.vstack([fp.corners(), fp.centre[None]])
        cols, rows = self.grid.world_to_cell(pts)
        h, w = self._wall_dist.shape
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        if not inside.any():
            return None
        return float(self._wall_dist[rows[inside], cols[inside]].min())

    def doorway(self, fp: Footprint) -> Footprint | None:
        """The doorway the footprint ``fp`` touches, as a footprint along the wall (length: the clear
        opening, width: the landmark's own), or None when the map shows none near it."""
        cfg = self.config
        th_all, off, s = self._thetas, self._offsets, self._s
        c0 = np.array([fp.cx, fp.cy])
        # The wall: the direction whose best line is the most occupied (found on every other offset and
        # sample). Only lines along it count: a line crossing walls or furniture at a slant can show a "gap"
        # between two stretches of wall.
        coarse = self._occupied_along(c0, th_all, off[::2], s[::2]).sum(axis=2).max(axis=1)
        along = _axial_diff(th_all, th_all[int(np.argmax(coarse))]) <= math.radians(cfg.wall_tolerance_deg) + 1e-9
        th = th_all[along]
        u = np.stack([np.cos(th), np.sin(th)], axis=1)  # (T, 2) along the line
        n = np.stack([-np.sin(th), np.cos(th)], axis=1)  # (T, 2) across it
        occ3 = self._occupied_along(c0, th, off, s)
        # A line along the wall, not past objects standing in front of it: at least wall_fraction as
        # occupied as the best line.
        count = occ3.sum(axis=2)  # (T, O)
        occ3 = occ3 & (count >= cfg.wall_fraction * count.max())[:, :, None]
        occ = occ3.reshape(len(th) * len(off), len(s))
        runs = _gaps(occ, self._flank_n, cfg.flank_fraction)
        if runs is None:
            return None
        line, a, b = runs  # profile index, first free sample, one past the last
        width = (b - a) * self._step
        ok = (width >= cfg.min_width_m) & (width <= cfg.max_width_m)
        line, a, b, width = line[ok], a[ok], b[ok], width[ok]
        if len(line) == 0:
            return None
        ti, oi = np.divmod(line, len(off))
        mid = s[0] + (a + b - 1) / 2 * self._step
        centre = c0 + u[ti] * mid[:, None] + n[ti] * off[oi][:, None]
        near = np.hypot(centre[:, 0] - fp.cx, centre[:, 1] - fp.cy) <= cfg.max_shift_m
        keep = [
            k for k in np.flatnonzero(near) if _segment_to_rect(centre[k], u[ti[k]], width[k] / 2, fp) <= cfg.touch_m
        ]
        if not keep:
            return None
        idx = np.array(keep)
        centre, width, theta = centre[idx], width[idx], th[ti[idx]]
        # the largest group of runs with centres within group_m of each other
        d = np.hypot(centre[:, None, 0] - centre[None, :, 0], centre[:, None, 1] - centre[None, :, 1])
        best = int(np.argmax((d <= cfg.group_m).sum(axis=1)))
        members = d[best] <= cfg.group_m
        c = np.median(centre[members], axis=0)
        # directions are axial (0 and 180 degrees are the same line): average doubled angles
        ang = 2 * theta[members]
        yaw = 0.5 * math.atan2(float(np.sin(ang).mean()), float(np.cos(ang).mean()))
        length = float(np.median(width[members]))
        side = min(fp.width, length)
        return Footprint(float(c[0]), float(c[1]), length, side, _wrap_half_pi(yaw))

    def _occupied_along(
        self, centre: NDArray[np.float64], th: NDArray[np.float64], off: NDArray[np.float64], s: NDArray[np.float64]
    ) -> NDArray[np.bool_]:
        """Occupancy (T, O, S) at ``centre + s·u(th) + off·n(th)`` for every direction, offset and sample."""
        u = np.stack([np.cos(th), np.sin(th)], axis=1)
        n = np.stack([-np.sin(th), np.cos(th)], axis=1)
        pts = (
            centre[None, None, None, :]
            + u[:, None, None, :] * s[None, None, :, None]
            + n[:, None, None, :] * off[None, :, None, None]
        )
        return self._lookup(pts.reshape(-1, 2)).reshape(len(th), len(off), len(s))

    def _lookup(self, xy: NDArray[np.float64]) -> NDArray[np.bool_]:
        col, row = self.grid.world_to_cell(xy)
        inside = (col >= 0) & (row >= 0) & (col < self.grid.width) & (row < self.grid.height)
        out = np.zeros(len(xy), bool)
        out[inside] = self._occupied[row[inside], col[inside]]
        return out


def _gaps(
    occ: NDArray[np.bool_], flank_n: int, flank_fraction: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]] | None:
    """Non-occupied runs ``[a, b)`` in each row of ``occ`` (P, S) with occupied flanks on both sides:
    (row, a, b) arrays, or None when there are none."""
    P, S = occ.shape
    o = occ.astype(np.int8)
    d = np.diff(o, axis=1)
    sp, sa = np.nonzero(d == -1)  # occupied at sa, free from sa + 1
    ep, eb = np.nonzero(d == 1)  # free at eb, occupied from eb + 1
    if len(sp) == 0 or len(ep) == 0:
        return None
    a = sa + 1
    b = eb + 1
    skey = sp * S + a
    ekey = ep * S + b
    j = np.searchsorted(ekey, skey)  # the first run end after each start (keys are sorted row-major)
    valid = j < len(ekey)
    j = np.minimum(j, len(ekey) - 1)
    valid &= ep[j] == sp
    line, a, b = sp[valid], a[valid], b[j[valid]]
    if len(line) == 0:
        return None
    # flank occupancy by prefix sums along each row
    csum = np.concatenate([np.zeros((P, 1), np.int32), np.cumsum(o, axis=1, dtype=np.int32)], axis=1)
    lo = np.maximum(a - flank_n, 0)
    hi = np.minimum(b + flank_n, S)
    left = (csum[line, a] - csum[line, lo]) >= flank_fraction * flank_n
    right = (csum[line, hi] - csum[line, b]) >= flank_fraction * flank_n
    ok = left & right
    return line[ok], a[ok], b[ok]


def _segment_to_rect(c: NDArray[np.float64], u: NDArray[np.float64], half: float, fp: Footprint) -> float:
    """Distance from the segment ``c ± half·u`` to the rectangle ``fp`` (0 when they meet)."""
    corners = fp.corners()
    ts = np.linspace(-half, half, 9)
    seg = c[None, :] + ts[:, None] * u[None, :]
    cy, sy = math.cos(fp.yaw), math.sin(fp.yaw)
    rel = seg - [fp.cx, fp.cy]
    along = np.abs(rel[:, 0] * cy + rel[:, 1] * sy) - fp.length / 2
    across = np.abs(-rel[:, 0] * sy + rel[:, 1] * cy) - fp.width / 2
    d_seg = float(np.min(np.hypot(np.maximum(along, 0), np.maximum(across, 0))))
    # and the rectangle's corners to the segment (a rectangle crossing the segment between samples)
    rc = corners - c
    t = np.clip(rc @ u, -half, half)
    d_corner = float(np.min(np.hypot(*(rc - t[:, None] * u[None, :]).T)))
    return min(d_seg, d_corner)


def _axial_diff(a: NDArray[np.float64], b: float) -> NDArray[np.float64]:
    """Angle between directions ``a`` and ``b`` as lines (0 to pi/2)."""
    d = np.abs((a - b) % math.pi)
    return np.minimum(d, math.pi - d)
