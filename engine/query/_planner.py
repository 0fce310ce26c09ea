"""Routes on an occupancy grid: traversable cells, travel-distance fields, paths.

Cells are nodes of an 8-connected graph (steps of ``resolution`` and ``resolution * sqrt(2)`` metres; a
diagonal step needs both cells beside it traversable, so paths never cut a corner). A cell is
traversable when it is free (unknown too, if ``unknown_traversable``) and its centre lies farther than
``robot_radius_m`` from every occupied (and, by default, unknown) cell centre: obstacles inflated by the
robot's radius, as Nav2's inflation layer does for the lethal zone. Node ``k`` is cell ``(col, row) =
(k % width, k // width)`` of :class:`engine.occupancy.OccupancyMap` (row 0 = the origin row).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from engine.errors import InputError
from engine.occupancy.mapio import OccupancyMap
from engine.query._errors import StartError

NO_NODE = -9999  # scipy's "no predecessor / no source"


@dataclass(frozen=True)
class PlannerConfig:
    """How the robot may move: ``robot_radius_m`` inflation, whether unknown cells may be crossed, and how
    far (metres) a start that lies inside the inflation (but in a free cell) may be moved to the nearest
    traversable cell."""

    robot_radius_m: float = 0.25
    unknown_traversable: bool = False
    start_snap_m: float = 0.35

    def __post_init__(self) -> None:
        for name in ("robot_radius_m", "start_snap_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a finite number of metres >= 0, got {v!r}")


@dataclass(frozen=True)
class DistanceField:
    """Travel distance (metres, inf where unreachable) from every node to the nearest of ``sources``.

    ``predecessor[k]`` is the next node from ``k`` towards its source (``NO_NODE`` at a source);
    ``source[k]`` the source node ``k`` is closest to. From a single-source field (``sources`` one node),
    ``predecessor`` leads back to that source as well.
    """

    sources: NDArray[np.int64]
    distance: NDArray[np.float64]
    predecessor: NDArray[np.int32]
    source: NDArray[np.int32]

    def walk(self, node: int) -> list[int]:
        """Nodes from ``node`` to its source, both included."""
        out = [node]
        pred = self.predecessor
        k = int(pred[node])
        while k != NO_NODE:
            out.append(k)
            k = int(pred[k])
        return out


def grid_key(grid: OccupancyMap) -> str:
    """A content hash of the grid (cells, geometry and thresholds): changes when the map changes."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(grid.data).tobytes())
    geometry = (grid.data.shape, grid.resolution, tuple(grid.origin), grid.occupied_thresh, grid.free_thresh)
    h.update(repr(geometry).encode())
    return h.hexdigest()


class GridPlanner:
    """Traversability, connectivity and distance fields of one grid under one :class:`PlannerConfig`."""

    def __init__(self, grid: OccupancyMap, config: PlannerConfig | None = None) -> None:
        self.grid = grid
        self.config = config or PlannerConfig()
        self.key = grid_key(grid)
        self.free = grid.free_mask()
        occupied = grid.occupied_mask()
        unknown = grid.unknown_mask()
        self.occupied = occupied
        self.unknown = unknown
        lethal = occupied if self.config.unknown_traversable else occupied | unknown
        passable = (self.free | unknown) if self.config.unknown_traversable else self.free
        if lethal.any():
            clearance = np.asarray(ndimage.distance_transform_edt(~lethal), dtype=np.float64) * grid.resolution
        else:
            clearance = np.full(lethal.shape, np.inf)
        self.clearance_m = clearance
        self.traversable: NDArray[np.bool_] = passable & (clearance > self.config.robot_radius_m)
        # 4-connected components equal the graph's: a diagonal step needs both side cells traversable.
        labels, _ = ndimage.label(self.traversable)
        self.component: NDArray[np.int32] = np.asarray(labels, dtype=np.int32).reshape(-1)
        self.graph = _grid_graph(self.traversable, grid.resolution)

    @property
    def width(self) -> int:
        return self.grid.width

    def node(self, col: int, row: int) -> int:
        return row * self.grid.width + col

    def cell(self, node: int) -> tuple[int, int]:
        """``(col, row)`` of a node."""
        return node % self.grid.width, node // self.grid.width

    def node_xy(self, nodes: NDArray[np.int64] | list[int]) -> NDArray[np.float64]:
        """Map-frame centres (N, 2) of nodes."""
        n = np.asarray(nodes, dtype=np.int64)
        return self.grid.cell_to_world(n % self.grid.width, n // self.grid.width)

    def field(self, sources: NDArray[np.int64]) -> DistanceField:
        """The multi-source travel-distance field grown from ``sources`` (node indices)."""
        src = np.unique(np.asarray(sources, dtype=np.int64))
        n = self.graph.shape[0]
        if len(src) == 0:
            return DistanceField(src, np.full(n, np.inf), np.full(n, NO_NODE, np.int32), np.full(n, NO_NODE, np.int32))
        dist, pred, source = dijkstra(self.graph, directed=True, indices=src, min_only=True, return_predecessors=True)
        return DistanceField(
            src, np.asarray(dist, np.float64), np.asarray(pred, np.int32), np.asarray(source, np.int32)
        )

    def start_node(self, xy: tuple[float, float]) -> tuple[int, float]:
        """The traversable node a robot at map point ``xy`` starts from, and how far it was moved (m).

        Raises :class:`StartError` when ``xy`` is outside the map, in an occupied or unknown cell (unless
        unknown is traversable), or closer to obstacles than the robot's radius with no traversable cell
        within ``start_snap_m``.
        """
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise StartError(f"start must be finite map coordinates (x, y) in metres, got ({x}, {y})")
        cols, rows = self.grid.world_to_cell([[x, y]])
        col, row = int(cols[0]), int(rows[0])
        g = self.grid
        if not (0 <= col < g.width and 0 <= row < g.height):
            lo = g.cell_to_world([0], [0])[0]
            hi = g.cell_to_world([g.width - 1], [g.height - 1])[0]
            raise StartError(
                f"start ({x:.2f}, {y:.2f}) is outside the map (cells span x {lo[0]:.2f}..{hi[0]:.2f}, "
                f"y {lo[1]:.2f}..{hi[1]:.2f} m)"
            )
        where = f"start ({x:.2f}, {y:.2f}), cell (col {col}, row {row})"
        if self.occupied[row, col]:
            raise StartError(f"{where} is inside an obstacle (occupied cell); give a start in free space")
        if self.unknown[row, col] and not self.config.unknown_traversable:
            raise StartError(f"{where} is in unknown space; give a start in free, mapped space")
        if self.traversable[row, col]:
            return self.node(col, row), 0.0
        reach = math.ceil(self.config.start_snap_m / g.resolution)
        r0, r1 = max(0, row - reach), min(g.height, row + reach + 1)
        c0, c1 = max(0, col - reach), min(g.width, col + reach + 1)
        rr, cc = np.nonzero(self.traversable[r0:r1, c0:c1])
        if len(rr):
            d = np.hypot(rr + r0 - row, cc + c0 - col) * g.resolution
            k = int(np.argmin(d))
            if d[k] <= self.config.start_snap_m:
                return self.node(int(cc[k] + c0), int(rr[k] + r0)), float(d[k])
        raise StartError(
            f"{where} is closer than the robot radius ({self.config.robot_radius_m} m) to an obstacle or unknown "
            f"space, with no traversable cell within {self.config.start_snap_m} m"
        )


def _grid_graph(traversable: NDArray[np.bool_], resolution: float) -> sp.csr_matrix:
    """Symmetric directed CSR graph over all cells (non-traversable cells have no edges)."""
    H, W = traversable.shape
    idx = np.arange(H * W, dtype=np.int64).reshape(H, W)
    t = traversable
    heads, tails, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r_sl = slice(0, H - dr)
        r_sl2 = slice(dr, H)
        if dc >= 0:
            c_sl, c_sl2 = slice(0, W - dc), slice(dc, W)
        else:
            c_sl, c_sl2 = slice(-dc, W), slice(0, W + dc)
        ok = t[r_sl, c_sl] & t[r_sl2, c_sl2]
        if dr and dc:  # no corner cutting: both side cells must be traversable
            ok &= t[r_sl2, c_sl] & t[r_sl, c_sl2]
        a, b = idx[r_sl, c_sl][ok], idx[r_sl2, c_sl2][ok]
        w = resolution * (math.sqrt(2.0) if dr and dc else 1.0)
        heads += [a, b]
        tails += [b, a]
        weights.append(np.full(2 * len(a), w))
    g = sp.csr_matrix((np.concatenate(weights), (np.concatenate(heads), np.concatenate(tails))), shape=(H * W, H * W))
    return g
