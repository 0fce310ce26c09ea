"""Shared by the engine tests (and tests/app's doorway tests): a doorway map, door jambs, a route reference, frames."""

from __future__ import annotations

import heapq
import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from engine import observation_from_points
from engine.occupancy import OccupancyMap

DOORWAY_RES = 0.05


def doorway_map() -> OccupancyMap:
    """8 m x 4 m, origin (0, -2). A wall on y = 0 (0.15 m thick) from x = 0 to 8 with an open 1 m doorway at
    x 3.0-4.0, and a closed one at x 6.0-7.0 (its leaf fills the opening). A row of bins stands 0.5 m in front
    of the wall with a 1 m gap between two of them (x 0.6-1.0 and 2.0-2.4)."""
    data = np.zeros((80, 160), np.int8)

    def fill(x0: float, x1: float, y0: float, y1: float) -> None:
        c0, c1 = round(x0 / DOORWAY_RES), round(x1 / DOORWAY_RES)
        r0, r1 = round((y0 + 2) / DOORWAY_RES), round((y1 + 2) / DOORWAY_RES)
        data[r0:r1, c0:c1] = 100

    fill(0.0, 3.0, -0.075, 0.075)
    fill(4.0, 6.0, -0.075, 0.075)
    fill(7.0, 8.0, -0.075, 0.075)
    fill(6.0, 7.0, -0.03, 0.03)  # the closed door's leaf: the wall's core, a recess in both faces
    fill(0.6, 1.0, 0.45, 0.85)
    fill(2.0, 2.4, 0.45, 0.85)
    return OccupancyMap(data, DOORWAY_RES, (0.0, -2.0, 0.0))


def door_jamb(x: float, stamp: int):  # type: ignore[no-untyped-def]
    """A door jamb on the wall y = 0: 0.1 m along it, through its depth, 2 m high."""
    rng = np.random.default_rng(stamp)
    pts = np.column_stack([rng.uniform(-0.05, 0.05, 300) + x, rng.uniform(-0.09, 0.09, 300), rng.uniform(0, 2, 300)])
    return observation_from_points("door", pts, stamp)


def reference_traversable(grid: OccupancyMap, radius: float) -> NDArray[np.bool_]:
    """Free cells clear of a ``radius`` disc dilation of lethal (occupied and unknown) cells: no engine.query code."""
    d = grid.data.astype(int)
    free = (d >= 0) & (d <= round(grid.free_thresh * 100))
    lethal = ~free & ~((d > round(grid.free_thresh * 100)) & (d < round(grid.occupied_thresh * 100)))
    lethal |= d < 0
    r = math.ceil(radius / grid.resolution)
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    disc = np.hypot(dr, dc) * grid.resolution <= radius
    return free & ~ndimage.binary_dilation(lethal, structure=disc)


def reference_distances(trav: NDArray[np.bool_], start: tuple[int, int], res: float) -> NDArray[np.float64]:
    """Plain Dijkstra from cell ``start`` (col, row): metres to every cell, inf where unreachable."""
    H, W = trav.shape
    dist = np.full((H, W), np.inf)
    c0, r0 = start
    dist[r0, c0] = 0.0
    heap = [(0.0, r0, c0)]
    steps = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while heap:
        d, r, c = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr, dc in steps:
            rr, cc = r + dr, c + dc
            if not (0 <= rr < H and 0 <= cc < W) or not trav[rr, cc]:
                continue
            if dr and dc and not (trav[r + dr, c] and trav[r, c + dc]):
                continue
            nd = d + res * (math.sqrt(2) if dr and dc else 1.0)
            if nd < dist[rr, cc]:
                dist[rr, cc] = nd
                heapq.heappush(heap, (nd, rr, cc))
    return dist


def validation_frames(n: int = 40, step: int = 100) -> list[np.ndarray]:
    """Colour of ``n`` rendered 640x480 frames, every ``step``-th pose of a patrol of validation building 1034."""
    from engine.sim.render import Renderer
    from engine.sim.robot import RobotConfig, T_from_xyyaw, patrol
    from engine.sim.world import generate_world

    world = generate_world(1034)
    robot = RobotConfig(width=640, height=480)
    _, poses = patrol(world, robot)
    renderer, K, T_bc = Renderer(world), robot.intrinsics(), robot.T_base_camera()
    picks = poses[:: step][:n]
    return [renderer.render(K, T_from_xyyaw(*map(float, p)) @ T_bc, True).color for p in picks]
