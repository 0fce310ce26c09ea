"""Where a robot should stand to visit a landmark: class-aware standoffs around its footprint.

Each class has a :class:`Standoff`: the distance to keep from the footprint's edge and which sides
of the rectangle a robot may stand at. ``faces`` (doors, benches): in front of either long side;
``front`` (wall-mounted extinguishers, hydrant cabinets, evacuation boxes): the one side that faces
free space (the side whose strip outside the rectangle has the most free cells, long sides
preferred); ``any`` (bins): any side. Per allowed side, the candidate is the traversable cell nearest
to the point ``standoff_m`` straight out from the middle of that side, within ``[min_m, max_m]`` of
the footprint, not beyond its ends, and with a clear line of sight along its heading to the footprint
(free cells only: never through a wall or past another object). When no side has one, any such cell
within ``fallback_max_m`` is taken. A candidate always faces the footprint's centre.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from engine.footprint import Footprint
from engine.query._planner import GridPlanner


class SideRule(enum.StrEnum):
    FACES = "faces"
    FRONT = "front"
    ANY = "any"


@dataclass(frozen=True)
class Standoff:
    """Goal placement for one class: metres from the footprint's edge, and the allowed sides."""

    standoff_m: float
    min_m: float
    max_m: float
    sides: SideRule
    fallback_max_m: float = 1.5


DEFAULT_STANDOFFS: dict[str, Standoff] = {
    "door": Standoff(0.7, 0.3, 1.2, SideRule.FACES),
    "bench": Standoff(0.6, 0.3, 1.2, SideRule.FACES),
    "rubbish_bin": Standoff(0.5, 0.3, 1.2, SideRule.ANY),
    "fire_extinguisher": Standoff(0.6, 0.3, 1.2, SideRule.FRONT),
    "fire_hydrant": Standoff(0.6, 0.3, 1.2, SideRule.FRONT),
    "evacuation_box": Standoff(0.6, 0.3, 1.2, SideRule.FRONT),
}
GENERIC_STANDOFF = Standoff(0.5, 0.3, 1.2, SideRule.ANY)

_PROBE_M = 0.6  # depth of the strip outside a side whose free fraction says "this side faces free space"
_LATERAL_SLACK_M = 0.25  # how far past a side's ends a goal may lie


@dataclass(frozen=True)
class GoalCandidate:
    """A place to stand: node, map position ``(x, y)`` metres, ``yaw`` (radians, facing the landmark),
    ``side`` it is on (``+width``/``-width`` = the long sides, ``+length``/``-length`` = the ends, ``any``),
    ``clearance_m`` to the footprint's edge."""

    node: int
    x: float
    y: float
    yaw: float
    side: str
    clearance_m: float


def goal_candidates(footprint: Footprint, standoff: Standoff, planner: GridPlanner) -> list[GoalCandidate]:
    """The goal candidates of one footprint, best side first (empty when none is within reach)."""
    g = planner.grid
    res = g.resolution
    fp = footprint
    hl, hw = fp.length / 2, fp.width / 2
    reach = math.hypot(hl, hw) + max(standoff.max_m, standoff.fallback_max_m, _PROBE_M) + res
    cols, rows = g.world_to_cell([[fp.cx - reach, fp.cy - reach], [fp.cx + reach, fp.cy + reach]])
    c0, c1 = max(0, int(cols.min())), min(g.width - 1, int(cols.max()))
    r0, r1 = max(0, int(rows.min())), min(g.height - 1, int(rows.max()))
    if c0 > c1 or r0 > r1:
        return []
    cgrid, rgrid = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
    cc, rr = cgrid.reshape(-1), rgrid.reshape(-1)
    xy = g.cell_to_world(cc, rr)
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    dx, dy = xy[:, 0] - fp.cx, xy[:, 1] - fp.cy
    along, across = dx * c + dy * s, -dx * s + dy * c
    edge = np.hypot(np.maximum(np.abs(along) - hl, 0.0), np.maximum(np.abs(across) - hw, 0.0))
    free = planner.free[rr, cc]
    trav = planner.traversable[rr, cc] & free  # a goal is in known free space even where unknown may be crossed
    # (name, outward coordinate, lateral coordinate, half depth, half lateral extent, outward unit normal, long side)
    sides = [
        ("+width", across, along, hw, hl, (-s, c), True),
        ("-width", -across, along, hw, hl, (s, -c), True),
        ("+length", along, across, hl, hw, (c, s), False),
        ("-length", -along, across, hl, hw, (-c, -s), False),
    ]
    scored = []
    for name, out, lat, half, lat_half, n, long_side in sides:
        probe = (out > half) & (out <= half + _PROBE_M) & (np.abs(lat) <= lat_half)
        score = float(free[probe].mean()) if probe.any() else 0.0
        zone = (
            trav
            & (out > half)
            & (np.abs(lat) <= lat_half + _LATERAL_SLACK_M)
            & (edge >= standoff.min_m)
            & (edge <= standoff.max_m)
        )
        if not zone.any():
            continue
        ideal = (fp.cx + n[0] * (half + standoff.standoff_m), fp.cy + n[1] * (half + standoff.standoff_m))
        k_zone = np.flatnonzero(zone)
        order = k_zone[np.argsort(np.hypot(xy[k_zone, 0] - ideal[0], xy[k_zone, 1] - ideal[1]), kind="stable")]
        k = next((int(k) for k in order[:_MAX_TRIES] if _sees(planner, fp, xy[k, 0], xy[k, 1])), -1)
        if k >= 0:
            scored.append((score + (0.15 if long_side else 0.0), long_side, name, k))
    scored.sort(key=lambda t: -t[0])
    if standoff.sides is SideRule.FRONT:
        chosen = scored[:1]
    elif standoff.sides is SideRule.FACES:
        chosen = [t for t in scored if t[1]] or scored
    else:
        chosen = scored
    picks = [(name, k) for _, _, name, k in chosen]
    if not picks:
        ring = np.flatnonzero(trav & (edge <= standoff.fallback_max_m) & (edge > 0))
        ring = ring[np.argsort(np.abs(edge[ring] - standoff.standoff_m), kind="stable")]
        k = next((int(k) for k in ring[:_MAX_TRIES] if _sees(planner, fp, xy[k, 0], xy[k, 1])), -1)
        if k < 0:
            return []
        picks = [("any", k)]
    out_list = []
    for name, k in picks:
        x, y = float(xy[k, 0]), float(xy[k, 1])
        out_list.append(
            GoalCandidate(
                node=int(rr[k]) * g.width + int(cc[k]),
                x=x,
                y=y,
                yaw=math.atan2(fp.cy - y, fp.cx - x),
                side=name,
                clearance_m=float(edge[k]),
            )
        )
    return out_list


def _sees(planner: GridPlanner, fp: Footprint, x: float, y: float) -> bool:
    """Whether the line of sight from ``(x, y)`` towards the footprint's centre (the goal's heading) crosses
    only free cells until it reaches the footprint.

    Cells within 1.5 cells of the footprint are exempt (the object itself is usually drawn occupied), so a
    goal behind a wall, or looking at the landmark past another object, is refused.
    """
    g = planner.grid
    length = math.hypot(fp.cx - x, fp.cy - y)
    t = np.linspace(0.0, 1.0, max(2, math.ceil(length / (0.5 * g.resolution)) + 1))
    px, py = x + t * (fp.cx - x), y + t * (fp.cy - y)
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    a, b = (px - fp.cx) * c + (py - fp.cy) * s, -(px - fp.cx) * s + (py - fp.cy) * c
    edge = np.hypot(np.maximum(np.abs(a) - fp.length / 2, 0.0), np.maximum(np.abs(b) - fp.width / 2, 0.0))
    before = np.flatnonzero(edge <= 1.5 * g.resolution)
    n = int(before[0]) if len(before) else len(t)
    cols, rows = g.world_to_cell(np.stack([px[:n], py[:n]], axis=1))
    inside = (cols >= 0) & (cols < g.width) & (rows >= 0) & (rows < g.height)
    return bool(inside.all() and planner.free[rows, cols].all())


_MAX_TRIES = 24  # zone cells tried per side, nearest to the ideal point first, until one sees the landmark


def standoff_for(class_name: str, standoffs: Mapping[str, Standoff]) -> Standoff:
    return standoffs.get(class_name, GENERIC_STANDOFF)
