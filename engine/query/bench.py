"""``semmap bench query``: nearest-landmark queries on a 500 x 500 grid with 1,000 landmarks.

The map is a generated floor (0.1 m cells, 50 x 50 m, a mall-sized floor): a lattice of 5 m rooms with
walls and door gaps (some walls have none: detours), pillars, and 1,000 landmarks of the six classes
(wall-mounted ones against walls), all but doors drawn occupied.
Timed per query: the whole :meth:`QueryEngine.answer` call for ``"nearest <class>"`` from a random free
start (grid and landmark hashing, cached-field lookup, path walk, the JSON-able dict), after one warm-up
query per class (the fields' build time is reported apart, as ``cold_ms``). The baseline, timed in the
same run on the same starts, is what an uncached planner does: one full single-source Dijkstra from the
start over the same graph, then the minimum over the class's goal cells, then the path; both must agree
on the travel distance (``agree``).
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.classes import CLASSES
from engine.footprint import Footprint
from engine.occupancy.mapio import OccupancyMap
from engine.query._answer import QueryEngine
from engine.query._planner import PlannerConfig

TARGET_P95_MS = 20.0

# class -> (length, width) metres, and whether it hangs on a wall
_SIZES = {
    "door": ((0.9, 0.06), True),
    "rubbish_bin": ((0.4, 0.4), False),
    "bench": ((1.5, 0.45), False),
    "fire_extinguisher": ((0.25, 0.2), True),
    "fire_hydrant": ((0.7, 0.2), True),
    "evacuation_box": ((0.5, 0.15), True),
}


@dataclass(frozen=True)
class BenchLandmark:
    id: int
    class_name: str
    footprint: Footprint


def bench_world(
    size: int = 500, n_landmarks: int = 1000, resolution: float = 0.1, seed: int = 0
) -> tuple[OccupancyMap, list[BenchLandmark]]:
    """The benchmark floor: a ``size`` x ``size`` grid and ``n_landmarks`` landmarks on it."""
    rng = np.random.default_rng(seed)
    data = np.zeros((size, size), np.int8)
    data[:2, :] = data[-2:, :] = 100
    data[:, :2] = data[:, -2:] = 100
    room = round(5.0 / resolution)
    wall = max(2, round(0.15 / resolution))
    door = round(1.2 / resolution)
    for k in range(room, size - wall, room):  # a lattice of 4 m rooms, a door gap in every wall segment
        data[k : k + wall, :] = 100
        data[:, k : k + wall] = 100
    for k in range(0, size, room):
        for j in range(room, size - wall, room):
            for horizontal in (True, False):
                if rng.random() < 0.85:  # some walls have no door: longer detours
                    g = k + int(rng.integers(wall + 2, max(wall + 3, room - door - 2)))
                    if horizontal:
                        data[j : j + wall, g : g + door] = 0
                    else:
                        data[g : g + door, j : j + wall] = 0
    for _ in range(size // 5):  # pillars
        r, c = (int(v) for v in rng.integers(4, size - 12, 2))
        data[r : r + 6, c : c + 6] = 100
    walls = data == 100
    free = ~walls
    # wall faces: free cells with a wall cell right next to them, and the direction towards the room
    faces = []
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        nb = np.zeros_like(walls)
        nb[max(dr, 0) : size + min(dr, 0), max(dc, 0) : size + min(dc, 0)] = walls[
            max(-dr, 0) : size + min(-dr, 0), max(-dc, 0) : size + min(-dc, 0)
        ]
        rr, cc = np.nonzero(free & nb)
        faces.append((rr, cc, -dc, -dr))  # outward normal (x, y) points away from the wall
    landmarks: list[BenchLandmark] = []
    taken = np.zeros_like(walls)
    tries = 0
    turn = 0
    while len(landmarks) < n_landmarks and tries < 200 * n_landmarks:
        tries += 1
        if tries % 50 == 0:  # this class found no room in 50 tries: go on with the next one
            turn += 1
        cls = CLASSES[(len(landmarks) + turn) % len(CLASSES)]
        (length, width), on_wall = _SIZES[cls]
        if on_wall:
            rr, cc, nx, ny = faces[int(rng.integers(4))]
            k = int(rng.integers(len(rr)))
            # the object's back against the wall face, its long side along the wall
            x = (cc[k] + 0.5) * resolution + nx * (width / 2 - resolution / 2)
            y = (rr[k] + 0.5) * resolution + ny * (width / 2 - resolution / 2)
            yaw = 0.0 if nx == 0 else math.pi / 2
        else:
            x, y = (float(v) for v in rng.uniform(0.5, size * resolution - 0.5, 2))
            yaw = float(rng.choice([0.0, math.pi / 2]))
        fp = Footprint(float(x), float(y), length, width, yaw)
        cells = np.floor(fp.corners() / resolution).astype(np.int32)
        lo, hi = cells.min(axis=0) - 1, cells.max(axis=0) + 2  # landmarks keep a margin between them
        if (lo < 0).any() or (hi > size).any():
            continue
        box = (slice(int(lo[1]), int(hi[1])), slice(int(lo[0]), int(hi[0])))
        if taken[box].any() or (not on_wall and walls[box].any()):
            continue
        taken[box] = True
        if cls != "door":  # objects are obstacles; a door is a leaf in the wall's face
            cv2.fillConvexPoly(data, cells, 100)
        landmarks.append(BenchLandmark(len(landmarks) + 1, cls, fp))
    return OccupancyMap(data, resolution), landmarks


def _pctl(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def _starts(engine: QueryEngine, grid: OccupancyMap, n: int, seed: int) -> NDArray[np.float64]:
    planner = engine.planner(grid)
    comp = planner.component.reshape(planner.traversable.shape)
    main = np.bincount(comp[comp > 0]).argmax()
    rows, cols = np.nonzero(comp == main)
    pick = np.random.default_rng(seed + 1).choice(len(rows), size=n, replace=False)
    return grid.cell_to_world(cols[pick], rows[pick])


def bench_query(
    size: int = 500,
    n_landmarks: int = 1000,
    queries: int = 200,
    baseline_queries: int = 30,
    seed: int = 0,
    robot_radius_m: float = 0.25,
    resolution: float = 0.1,
    printer: Callable[[str], None] | None = print,
    json_path: str | Path | None = None,
) -> dict[str, Any]:
    """Time cached nearest queries against an uncached Dijkstra per query; returns (and prints) the JSON.

    ``json_path``: also write the result there (keys ``p50_ms``, ``p95_ms``, ``baseline_p50_ms``,
    ``baseline_p95_ms``, ``ratio_p50``, ``ratio_p95``, ``meets_target``, ...).
    """
    t0 = time.perf_counter()
    grid, landmarks = bench_world(size, n_landmarks, resolution, seed)
    t_world = time.perf_counter() - t0
    engine = QueryEngine(PlannerConfig(robot_radius_m=robot_radius_m))
    texts = [f"nearest {c.replace('_', ' ')}" for c in CLASSES]
    cold: dict[str, float] = {}
    t = time.perf_counter()
    engine.planner(grid)
    cold["planner_ms"] = (time.perf_counter() - t) * 1e3
    starts = _starts(engine, grid, queries, seed)
    t = time.perf_counter()
    engine.answer("how many landmarks", landmarks, grid)  # goal candidates of every landmark
    cold["goals_ms"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    for text in texts:  # one field per class
        engine.answer(text, landmarks, grid, start_xy=(float(starts[0, 0]), float(starts[0, 1])))
    cold["class_fields_ms"] = (time.perf_counter() - t) * 1e3

    cached_ms: list[float] = []
    travel: list[float | None] = []
    for k in range(queries):
        text = texts[k % len(texts)]
        t = time.perf_counter()
        ans = engine.answer(text, landmarks, grid, start_xy=(float(starts[k, 0]), float(starts[k, 1])))
        cached_ms.append((time.perf_counter() - t) * 1e3)
        travel.append(ans["travel_m"])

    # baseline: no field cache, one full Dijkstra from each start
    state = engine._map(grid)
    lset = engine._landmark_set(state, landmarks, None)
    planner = state.planner
    base_ms: list[float] = []
    agree = 0
    for k in range(min(baseline_queries, queries)):
        cls = CLASSES[k % len(CLASSES)]
        t = time.perf_counter()
        node, _ = planner.start_node((float(starts[k, 0]), float(starts[k, 1])))
        f = planner.field(np.array([node], dtype=np.int64))
        best, best_node = math.inf, -1
        for i in lset.by_class.get(cls, []):
            for c in lset.candidates[i]:
                d = float(f.distance[c.node])
                if d < best:
                    best, best_node = d, c.node
        if best_node >= 0:
            path = f.walk(best_node)[::-1]
            xy = planner.node_xy(path)
            best = float(np.hypot(*np.diff(np.vstack([starts[k], xy]), axis=0).T).sum())
        base_ms.append((time.perf_counter() - t) * 1e3)
        got = travel[k]
        agree += int((got is None and best_node < 0) or (got is not None and abs(got - best) < 1e-6))

    p50, p95 = statistics.median(cached_ms), _pctl(cached_ms, 95)
    b50, b95 = statistics.median(base_ms), _pctl(base_ms, 95)
    result: dict[str, Any] = {
        "bench": "query",
        "grid": [grid.width, grid.height],
        "resolution_m": grid.resolution,
        "landmarks": len(landmarks),
        "queries": queries,
        "p50_ms": p50,
        "p95_ms": p95,
        "max_ms": max(cached_ms),
        "baseline": "uncached: one full single-source Dijkstra from the start per query (same graph and goals)",
        "baseline_queries": len(base_ms),
        "baseline_p50_ms": b50,
        "baseline_p95_ms": b95,
        "ratio_p50": b50 / p50,
        "ratio_p95": b95 / p95,
        "agree": f"{agree}/{len(base_ms)}",
        "cold_ms": cold,
        "world_ms": t_world * 1e3,
        "target_p95_ms": TARGET_P95_MS,
        "meets_target": p95 <= TARGET_P95_MS,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(result, indent=2) + "\n")
    if printer is not None:
        printer(
            f"nearest query, {grid.width}x{grid.height} grid, {len(landmarks)} landmarks, {queries} queries: "
            f"p50 {p50:.2f} ms, p95 {p95:.2f} ms (target <= {TARGET_P95_MS:.0f} ms: "
            f"{'met' if result['meets_target'] else 'NOT met'})\n"
            f"baseline (uncached Dijkstra per query, {len(base_ms)} queries): p50 {b50:.1f} ms, p95 {b95:.1f} ms; "
            f"ratio p50 {b50 / p50:.1f}x, p95 {b95 / p95:.1f}x; same travel distance in {result['agree']}\n"
            f"cold: planner {cold['planner_ms']:.0f} ms, goals {cold['goals_ms']:.0f} ms, "
            f"{len(texts)} class fields {cold['class_fields_ms']:.0f} ms"
        )
    return result


if __name__ == "__main__":
    bench_query()
