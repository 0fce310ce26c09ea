"""Queries on the source paper's real SLAM map and its six landmarks (../shared/fixtures/paper-map1)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import ndimage

from engine.errors import InputError
from engine.footprint import Footprint
from engine.io import load_paper_rectangles
from engine.occupancy.mapio import OccupancyMap
from engine.query import DEFAULT_STANDOFFS, PlannerConfig, QueryEngine, StartError, goal_candidates
from engine.registration import Landmark
from tests.engine.helpers import reference_distances, reference_traversable

RADIUS_M = 0.25


@pytest.fixture(scope="module")
def paper(fixtures: Path) -> tuple[OccupancyMap, list[Landmark]]:
    folder = fixtures / "paper-map1"
    grid = OccupancyMap.load(folder / "map.yaml")
    return grid, [p.landmark for p in load_paper_rectangles(folder / "semantic_rectangles.yaml")]


def _distance_to_rectangle(x: float, y: float, fp: Footprint) -> float:
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    a, b = (x - fp.cx) * c + (y - fp.cy) * s, -(x - fp.cx) * s + (y - fp.cy) * c
    return math.hypot(max(abs(a) - fp.length / 2, 0.0), max(abs(b) - fp.width / 2, 0.0))


def _cell(grid: OccupancyMap, x: float, y: float) -> tuple[int, int]:
    ox, oy, _ = grid.origin
    return math.floor((x - ox) / grid.resolution), math.floor((y - oy) / grid.resolution)


def _free_starts(grid: OccupancyMap, n: int, seed: int = 7) -> list[tuple[float, float]]:
    """Cell centres at least 0.6 m from anything occupied or unknown, picked at random."""
    known_free = (grid.data >= 0) & (grid.data <= 19)
    clearance = np.asarray(ndimage.distance_transform_edt(known_free)) * grid.resolution
    rows, cols = np.nonzero(clearance > 0.6)
    pick = np.random.default_rng(seed).choice(len(rows), size=n, replace=False)
    ox, oy, _ = grid.origin
    return [(ox + (cols[k] + 0.5) * grid.resolution, oy + (rows[k] + 0.5) * grid.resolution) for k in pick]


def _disc_is_free(grid: OccupancyMap, x: float, y: float, radius: float) -> bool:
    col, row = _cell(grid, x, y)
    r = math.ceil(radius / grid.resolution)
    patch = grid.data[row - r : row + r + 1, col - r : col + r + 1].astype(int)
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    inside = np.hypot(dr, dc) * grid.resolution <= radius
    return bool(((patch >= 0) & (patch <= 19))[inside].all())


def _polyline_cells_free(grid: OccupancyMap, points: NDArray[np.float64]) -> bool:
    for (x0, y0), (x1, y1) in itertools.pairwise(points):
        n = max(2, math.ceil(math.hypot(x1 - x0, y1 - y0) / 0.01))
        for t in np.linspace(0.0, 1.0, n):
            col, row = _cell(grid, x0 + t * (x1 - x0), y0 + t * (y1 - y0))
            if not 0 <= grid.data[row, col] <= 19:
                return False
    return True


def test_nearest_fire_extinguisher_on_the_real_map_is_a_free_reachable_goal_facing_it(
    paper: tuple[OccupancyMap, list[Landmark]],
) -> None:
    grid, landmarks = paper
    extinguisher = next(lm for lm in landmarks if lm.class_name == "fire_extinguisher")
    engine = QueryEngine(PlannerConfig(robot_radius_m=RADIUS_M))
    for start in _free_starts(grid, 8):
        ans = engine.answer("nearest fire extinguisher", landmarks, grid, start_xy=start)
        json.dumps(ans, allow_nan=False)  # JSON-able as it is
        assert ans["parse"]["intent"] == "nearest" and ans["parse"]["class"] == "fire_extinguisher"
        assert ans["landmark"]["id"] == extinguisher.id and ans["reachable"] is True
        goal = ans["goal"]
        assert goal["header"]["frame_id"] == "map"
        gx, gy = goal["pose"]["position"]["x"], goal["pose"]["position"]["y"]
        q = goal["pose"]["orientation"]
        assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, abs_tol=1e-9)
        assert q["x"] == 0.0 and q["y"] == 0.0
        # free, known space for the whole robot disc, within 1.5 m of the footprint, facing it
        assert _disc_is_free(grid, gx, gy, RADIUS_M)
        fp = extinguisher.footprint
        assert 0.0 < _distance_to_rectangle(gx, gy, fp) <= 1.5
        yaw = 2 * math.atan2(q["z"], q["w"])
        bearing = math.atan2(fp.cy - gy, fp.cx - gx)
        assert abs(math.remainder(yaw - bearing, math.tau)) <= math.radians(20)
        # the path: from the start to the goal through known free cells, no shorter than a straight line
        pts = np.array(ans["path"]["points"])
        assert np.allclose(pts[0], start) and np.allclose(pts[-1], (gx, gy))
        assert _polyline_cells_free(grid, pts)
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        assert math.isclose(ans["path"]["length_m"], length, rel_tol=1e-9)
        assert math.isclose(ans["travel_m"], length, rel_tol=1e-9)
        assert length >= math.hypot(gx - start[0], gy - start[1]) - 1e-9
        assert ans["straight_line_m"] == pytest.approx(math.hypot(fp.cx - start[0], fp.cy - start[1]))


def test_the_wall_mounted_extinguishers_front_is_the_room_side(
    paper: tuple[OccupancyMap, list[Landmark]],
) -> None:
    """The goal stands where free space is: the strip between goal and footprint is free, not wall."""
    grid, landmarks = paper
    ans = QueryEngine().answer("where is the fire extinguisher", landmarks, grid)
    assert ans["reachable"] is None and ans["path"] is None  # no start: a place, not a route
    gx, gy = ans["goal"]["pose"]["position"]["x"], ans["goal"]["pose"]["position"]["y"]
    fp = Footprint(**ans["landmark"]["footprint"])
    steps = np.linspace(0.0, 1.0, 50)
    outside = [
        (gx + t * (fp.cx - gx), gy + t * (fp.cy - gy))
        for t in steps
        if _distance_to_rectangle(gx + t * (fp.cx - gx), gy + t * (fp.cy - gy), fp) > 0.05
    ]
    assert outside and all(0 <= grid.data[_cell(grid, x, y)[::-1]] <= 19 for x, y in outside)


def test_a_start_inside_a_wall_is_a_clear_error(paper: tuple[OccupancyMap, list[Landmark]]) -> None:
    grid, landmarks = paper
    rows, cols = np.nonzero(grid.occupied_mask())
    ox, oy, _ = grid.origin
    wall = (ox + (cols[len(cols) // 2] + 0.5) * grid.resolution, oy + (rows[len(rows) // 2] + 0.5) * grid.resolution)
    with pytest.raises(StartError, match="inside an obstacle") as info:
        QueryEngine().answer("nearest fire extinguisher", landmarks, grid, start_xy=wall)
    assert isinstance(info.value, InputError) and f"{wall[0]:.2f}" in str(info.value)
    rows, cols = np.nonzero(grid.unknown_mask())
    unknown = (ox + (cols[0] + 0.5) * grid.resolution, oy + (rows[0] + 0.5) * grid.resolution)
    with pytest.raises(StartError, match="unknown space"):
        QueryEngine().answer("nearest fire extinguisher", landmarks, grid, start_xy=unknown)
    with pytest.raises(StartError, match="outside the map"):
        QueryEngine().answer("nearest door", landmarks, grid, start_xy=(100.0, 0.0))


def test_nearest_needs_a_start_but_count_and_list_do_not(paper: tuple[OccupancyMap, list[Landmark]]) -> None:
    grid, landmarks = paper
    engine = QueryEngine()
    with pytest.raises(StartError, match="needs a start"):
        engine.answer("nearest door", landmarks, grid)
    count = engine.answer("how many doors", landmarks, grid)
    assert count["count"] == 2 and count["by_class"] == {"door": 2}
    everything = engine.answer("how many landmarks", landmarks, grid)
    assert everything["count"] == 6 and sum(everything["by_class"].values()) == 6
    listing = engine.answer("all doors", landmarks, grid)
    assert [r["landmark"]["id"] for r in listing["results"]] == [1, 2]
    assert all(r["goal"] is not None and r["travel_m"] is None for r in listing["results"])


def test_a_robot_named_in_the_words_is_the_start(paper: tuple[OccupancyMap, list[Landmark]]) -> None:
    grid, landmarks = paper
    engine = QueryEngine()
    start = _free_starts(grid, 1, seed=3)[0]
    by_robot = engine.answer("closest door to robot 2", landmarks, grid, robots={"2": (*start, 0.3)})
    by_xy = engine.answer("closest door", landmarks, grid, start_xy=start)
    assert by_robot["start"]["robot_id"] == "2"
    assert by_robot["landmark"]["id"] == by_xy["landmark"]["id"]
    assert by_robot["travel_m"] == pytest.approx(by_xy["travel_m"])
    with pytest.raises(InputError, match="robot '7' has no known pose; robots with a pose: 2"):
        engine.answer("closest door to robot 7", landmarks, grid, robots={"2": start})


def test_nearest_door_on_the_real_map_is_the_route_nearest_of_an_independent_search(
    paper: tuple[OccupancyMap, list[Landmark]],
) -> None:
    grid, landmarks = paper
    engine = QueryEngine(PlannerConfig(robot_radius_m=RADIUS_M))
    planner = engine.planner(grid)
    trav = reference_traversable(grid, RADIUS_M)
    assert np.array_equal(trav, planner.traversable)
    doors = [lm for lm in landmarks if lm.class_name == "door"]
    goals = {d.id: goal_candidates(d.footprint, DEFAULT_STANDOFFS["door"], planner) for d in doors}
    for start in _free_starts(grid, 2, seed=11):
        ref = reference_distances(trav, _cell(grid, *start), grid.resolution)
        route = {i: min(ref[c.node // grid.width, c.node % grid.width] for c in cands) for i, cands in goals.items()}
        ans = engine.answer("nearest door", landmarks, grid, start_xy=start)
        assert route[ans["landmark"]["id"]] == pytest.approx(min(route.values()), abs=1e-9)
        assert ans["travel_m"] == pytest.approx(min(route.values()), abs=1e-6)  # starts are cell centres
