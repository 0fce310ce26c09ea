"""Nearest by route, checked against an independent shortest-path search over the true grid.

The reference (tests/engine/helpers.py) shares no code with engine.query's planner: its own inflation (a disc
dilation of occupied and unknown cells), its own 8-connected Dijkstra (heapq, no corner cutting), its own distances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from engine.footprint import Footprint
from engine.occupancy.mapio import OccupancyMap
from engine.query import DEFAULT_STANDOFFS, PlannerConfig, QueryEngine, goal_candidates
from engine.sim.world import generate_world
from tests.engine.helpers import reference_distances, reference_traversable

RADIUS_M = 0.25
RES = 0.1


@dataclass(frozen=True)
class Thing:
    id: int
    class_name: str
    footprint: Footprint


def _centre(grid: OccupancyMap, col: int, row: int) -> tuple[float, float]:
    ox, oy, _ = grid.origin
    return ox + (col + 0.5) * grid.resolution, oy + (row + 0.5) * grid.resolution


def _cell(grid: OccupancyMap, x: float, y: float) -> tuple[int, int]:
    ox, oy, _ = grid.origin
    return math.floor((x - ox) / grid.resolution), math.floor((y - oy) / grid.resolution)


def test_nearest_by_route_matches_an_independent_search_on_generated_buildings() -> None:
    behind_a_wall = sum(_check_building(seed) for seed in (1, 2, 3))
    assert behind_a_wall >= 1  # the straight-line nearest was not the route nearest at least once


def _check_building(seed: int) -> int:
    """Checks one building from 4 random starts; returns how often the straight-line nearest lost."""
    world = generate_world(seed)
    grid = world.occupancy(resolution=RES)
    truth = world.ground_truth()
    engine = QueryEngine(PlannerConfig(robot_radius_m=RADIUS_M))
    planner = engine.planner(grid)
    trav = reference_traversable(grid, RADIUS_M)
    assert np.array_equal(trav, planner.traversable)
    goals = {o.id: goal_candidates(o.footprint, DEFAULT_STANDOFFS[o.class_name], planner) for o in truth}
    for cands in goals.values():
        for c in cands:  # every goal the engine may choose is traversable by the reference's rules
            col, row = c.node % grid.width, c.node // grid.width
            assert trav[row, col]
    rows, cols = np.nonzero(trav)
    rng = np.random.default_rng(seed)
    classes = sorted({o.class_name for o in truth})
    behind_a_wall = 0
    for k in rng.choice(len(rows), size=4, replace=False):
        start_cell = (int(cols[k]), int(rows[k]))
        start = _centre(grid, *start_cell)
        ref = reference_distances(trav, start_cell, RES)
        for cls in classes:
            members = [o for o in truth if o.class_name == cls]
            route = {
                o.id: min((ref[c.node // grid.width, c.node % grid.width] for c in goals[o.id]), default=math.inf)
                for o in members
            }
            best = min(route.values())
            ans = engine.answer(f"nearest {cls.replace('_', ' ')}", truth, grid, start_xy=start)
            if math.isinf(best):
                assert ans["results"] == [] and ans["landmark"] is None
                assert sorted(u["id"] for u in ans["unreachable"]) == sorted(o.id for o in members)
                continue
            winners = {i for i, d in route.items() if d <= best + 1e-9}
            assert ans["landmark"]["id"] in winners, (seed, start, cls, route, ans["landmark"]["id"])
            assert ans["reachable"] is True
            assert ans["travel_m"] == pytest.approx(best, abs=1e-6)
            assert ans["travel_m"] >= ans["straight_line_m"] - 1.5  # the goal stands off the footprint
            flagged = {u["id"] for u in ans["unreachable"]}
            assert flagged == {i for i, d in route.items() if math.isinf(d)}
            straight = min(members, key=lambda o: math.hypot(o.footprint.cx - start[0], o.footprint.cy - start[1]))
            if straight.id not in winners:
                behind_a_wall += 1
        # k nearest: the same order as the reference
        doors = [o for o in truth if o.class_name == "door"]
        ranked = sorted(
            (d, o.id)
            for o in doors
            if math.isfinite(
                d := min((ref[c.node // grid.width, c.node % grid.width] for c in goals[o.id]), default=math.inf)
            )
        )
        got = engine.answer("3 nearest doors", truth, grid, start_xy=start)
        assert [r["travel_m"] for r in got["results"]] == pytest.approx([d for d, _ in ranked[:3]], abs=1e-6)
    return behind_a_wall


def _walled_room() -> OccupancyMap:
    """6 x 4 m of free space at 0.1 m, a wall at x = 3.0 from y = 0 to 3.2 m (a gap above it)."""
    data = np.zeros((40, 60), np.int8)
    data[0, :] = data[-1, :] = 100
    data[:, 0] = data[:, -1] = 100
    data[:32, 30:32] = 100
    return OccupancyMap(data, 0.1, (0.0, 0.0, 0.0))


def _bin(i: int, x: float, y: float) -> Thing:
    return Thing(i, "rubbish_bin", Footprint(x, y, 0.4, 0.4, 0.0))


def test_the_straight_line_nearest_behind_a_wall_loses_to_the_route_nearest() -> None:
    grid = _walled_room()
    behind, open_side = _bin(1, 3.6, 1.0), _bin(2, 1.0, 3.0)
    start = (2.0, 1.0)
    assert math.dist(start, (3.6, 1.0)) < math.dist(start, (1.0, 3.0))  # bin 1 is closer as the crow flies
    engine = QueryEngine(PlannerConfig(robot_radius_m=0.2))
    ans = engine.answer("nearest bin", [behind, open_side], grid, start_xy=start)
    assert ans["landmark"]["id"] == 2
    both = engine.answer("2 nearest bins", [behind, open_side], grid, start_xy=start)
    assert [r["landmark"]["id"] for r in both["results"]] == [2, 1]
    far, near = both["results"][1], both["results"][0]
    assert far["straight_line_m"] < near["straight_line_m"] and far["travel_m"] > near["travel_m"] + 2.0
    # the route to bin 1 goes round the wall's end, above y = 3.2 m
    assert max(p[1] for p in far["path"]["points"]) > 3.2


def test_unreachable_landmarks_are_flagged_not_skipped() -> None:
    grid = _walled_room()
    grid.data[:32, 30:32] = 100
    grid.data[31:33, 30:60] = 100  # close the right half off: bin 1 is now walled in
    engine = QueryEngine(PlannerConfig(robot_radius_m=0.2))
    inside, outside = _bin(1, 4.5, 1.5), _bin(2, 1.0, 3.0)
    ans = engine.answer("nearest bin", [inside, outside], grid, start_xy=(2.0, 1.0))
    assert ans["landmark"]["id"] == 2
    assert [u["id"] for u in ans["unreachable"]] == [1] and "no route" in ans["unreachable"][0]["reason"]
    only = engine.answer("nearest bin", [inside], grid, start_xy=(2.0, 1.0))
    assert only["results"] == [] and only["reachable"] is None and [u["id"] for u in only["unreachable"]] == [1]
    assert "not reachable" in only["message"] or "no rubbish bin is reachable" in only["message"]
    listing = engine.answer("all bins", [inside, outside], grid, start_xy=(2.0, 1.0))
    assert {r["landmark"]["id"]: r["reachable"] for r in listing["results"]} == {1: False, 2: True}


def test_fields_are_invalidated_when_the_map_or_the_landmarks_change() -> None:
    grid = _walled_room()
    engine = QueryEngine(PlannerConfig(robot_radius_m=0.2))
    behind, open_side = _bin(1, 3.6, 1.0), _bin(2, 1.0, 3.0)
    start = (2.0, 1.0)
    assert engine.answer("nearest bin", [behind, open_side], grid, start_xy=start)["landmark"]["id"] == 2
    # landmarks change: bin 2 is gone
    assert engine.answer("nearest bin", [behind], grid, start_xy=start)["landmark"]["id"] == 1
    # map changes in place: the wall opens at the bottom, so bin 1 is now the route nearest too
    grid.data[1:12, 30:32] = 0
    ans = engine.answer("nearest bin", [behind, open_side], grid, start_xy=start)
    assert ans["landmark"]["id"] == 1 and ans["travel_m"] < 2.0


def test_a_start_next_to_a_wall_is_moved_to_the_nearest_traversable_cell() -> None:
    grid = _walled_room()
    engine = QueryEngine(PlannerConfig(robot_radius_m=0.2))
    ans = engine.answer("nearest bin", [_bin(2, 1.0, 3.0)], grid, start_xy=(2.85, 1.0))  # 0.15 m from the wall
    assert ans["reachable"] is True and 0.0 < ans["start"]["snapped_m"] <= 0.35


def test_goals_stay_in_known_free_space_even_when_unknown_may_be_crossed() -> None:
    grid = _walled_room()
    grid.data[1:-1, 45:-1] = -1  # everything east of x = 4.5 m unknown: bin 1's east side too
    engine = QueryEngine(PlannerConfig(robot_radius_m=0.2, unknown_traversable=True))
    planner = engine.planner(grid)
    for cand in goal_candidates(Footprint(4.0, 1.0, 0.4, 0.4, 0.0), DEFAULT_STANDOFFS["rubbish_bin"], planner):
        assert grid.data[cand.node // grid.width, cand.node % grid.width] == 0
    ans = engine.answer("nearest bin", [_bin(1, 4.0, 1.0)], grid, start_xy=(5.0, 3.5))  # a start in unknown space
    assert ans["reachable"] is True
    g = ans["goal"]["pose"]["position"]
    col, row = _cell(grid, g["x"], g["y"])
    assert grid.data[row, col] == 0 and g["x"] < 4.5


def test_robot_ids_match_whatever_their_case() -> None:
    grid = _walled_room()
    ans = QueryEngine().answer(
        "nearest bin from robot R1", [_bin(2, 1.0, 3.0)], grid, robots={"R1": {"x": 2.0, "y": 1.0}}
    )
    assert ans["start"]["x"] == 2.0 and ans["landmark"]["id"] == 2


def _edge_distance(x: float, y: float, fp: Footprint) -> float:
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    a, b = (x - fp.cx) * c + (y - fp.cy) * s, -(x - fp.cx) * s + (y - fp.cy) * c
    return math.hypot(max(abs(a) - fp.length / 2, 0.0), max(abs(b) - fp.width / 2, 0.0))


def test_every_goal_on_generated_buildings_is_free_near_facing_and_in_sight_of_its_landmark() -> None:
    checked = 0
    for seed in (1, 2, 3):
        world = generate_world(seed)
        grid = world.occupancy(resolution=0.05)
        planner = QueryEngine(PlannerConfig(robot_radius_m=RADIUS_M)).planner(grid)
        trav = reference_traversable(grid, RADIUS_M)
        for o in world.ground_truth():
            fp = o.footprint
            for c in goal_candidates(fp, DEFAULT_STANDOFFS[o.class_name], planner):
                col, row = c.node % grid.width, c.node // grid.width
                assert trav[row, col] and (c.x, c.y) == pytest.approx(_centre(grid, col, row))
                assert 0.25 <= _edge_distance(c.x, c.y, fp) <= 1.5
                assert abs(math.remainder(c.yaw - math.atan2(fp.cy - c.y, fp.cx - c.x), math.tau)) < 1e-9
                # in sight: the straight line to the footprint crosses free cells until it reaches it
                for t in np.linspace(0.0, 1.0, 80):
                    x, y = c.x + t * (fp.cx - c.x), c.y + t * (fp.cy - c.y)
                    if _edge_distance(x, y, fp) <= 0.1:
                        break
                    cc, rr = _cell(grid, x, y)
                    assert grid.data[rr, cc] == 0, (seed, o.id, o.class_name, c)
                checked += 1
    assert checked > 100
