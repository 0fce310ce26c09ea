"""Procedural floors of public buildings from a seed, with exact ground truth.

Layout: a lobby (open area with lift doors) at the west end, a corridor (1.8-3 m wide) running east,
rooms of 3.5-6.5 m on both sides with a door each (some open: the patrol enters those), walls of
0.15 m. Objects stand where they do in real buildings: extinguishers on brackets or stands and hose
cabinets on corridor walls (often side by side), evacuation boxes on walls, benches in rows along
a corridor wall and in the lobby with bins beside them (sometimes two bins together), doors in every
room wall and a pair of lift doors; distractors (plant pots, chairs, signs, radiators) between them.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.footprint import Footprint
from engine.occupancy import OccupancyMap
from engine.sim import objects as fam
from engine.sim.mesh import Mesh, box, concat

WALL_T = 0.15
DOOR_H = 2.1


@dataclass(frozen=True)
class GroundTruthObject:
    """One object: ``footprint`` is the minimum-area rectangle of its mesh's x-y; heights in metres."""

    id: int
    class_name: str
    footprint: Footprint
    z_min: float
    z_max: float
    yaw: float

    @property
    def position(self) -> tuple[float, float, float]:
        return (self.footprint.cx, self.footprint.cy, (self.z_min + self.z_max) / 2)


@dataclass
class SimObject:
    id: int
    kind: str
    """A class name from :data:`engine.classes.CLASSES`, or a distractor kind."""
    detectable: bool
    mesh: Mesh
    yaw: float

    def ground_truth(self) -> GroundTruthObject:
        v = self.mesh.vertices
        return GroundTruthObject(
            self.id, self.kind, Footprint.from_points_xy(v[:, :2]), float(v[:, 2].min()), float(v[:, 2].max()), self.yaw
        )


@dataclass
class Room:
    x0: float
    x1: float
    y0: float
    y1: float
    door_x: float
    door_open: bool
    north: bool

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)


@dataclass
class World:
    """A generated floor: structure mesh, objects, and the facts the patrol planner needs."""

    seed: int
    width: float
    height: float
    ceiling: float
    lobby_w: float
    corridor_y0: float
    corridor_y1: float
    structure: Mesh
    objects: list[SimObject]
    rooms: list[Room]
    wall_boxes: list[tuple[float, float, float, float]] = field(default_factory=list)
    """Wall rectangles (xmin, ymin, xmax, ymax) in the map, for the exact occupancy grid."""
    light: tuple[float, float, float] = (0.3, 0.2, 0.93)
    ambient: float = 0.35

    def ground_truth(self) -> list[GroundTruthObject]:
        """The detectable objects (the six classes), by id."""
        return [o.ground_truth() for o in self.objects if o.detectable]

    def occupancy(self, resolution: float = 0.05, z_band: tuple[float, float] = (0.1, 1.8)) -> OccupancyMap:
        """The exact occupancy grid: walls and everything in the height band occupied, inside free."""
        pad = 1.0
        cols = math.ceil((self.width + 2 * pad) / resolution)
        rows = math.ceil((self.height + 2 * pad) / resolution)
        data = np.full((rows, cols), -1, np.int8)
        ox, oy = -pad, -pad

        def cells(pts: NDArray[np.float64]) -> NDArray[np.int32]:
            return np.round((pts - [ox, oy]) / resolution - 0.5).astype(np.int32)

        inside = np.array([[0, 0], [self.width, 0], [self.width, self.height], [0, self.height]], float)
        cv2.fillPoly(data, [cells(inside)], 0)
        for x0, y0, x1, y1 in self.wall_boxes:
            cv2.fillPoly(data, [cells(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))], 100)
        for o in self.objects:
            tri = o.mesh.vertices[o.mesh.faces]  # (F, 3, 3)
            lo, hi = tri[:, :, 2].min(axis=1), tri[:, :, 2].max(axis=1)
            keep = (hi >= z_band[0]) & (lo <= z_band[1])
            # one polygon per call: fillPoly's even-odd rule would cancel a top face against its bottom
            for poly in cells(tri[keep, :, :2].reshape(-1, 2)).reshape(-1, 3, 2):
                cv2.fillConvexPoly(data, poly, 100)
        return OccupancyMap(data, resolution, (ox, oy, 0.0), 0.65, 0.196)


class _Walls:
    """Wall boxes with openings, collected as meshes and rectangles."""

    def __init__(self, rng: np.random.Generator, ceiling: float) -> None:
        base = fam.pick(rng, [(0.86, 0.84, 0.78), (0.8, 0.8, 0.8), (0.9, 0.88, 0.84), (0.72, 0.76, 0.8)])
        self.rng, self.ceiling, self.base = rng, ceiling, base
        self.meshes: list[Mesh] = []
        self.rects: list[tuple[float, float, float, float]] = []

    def _piece(self, x0: float, y0: float, x1: float, y1: float, z0: float, z1: float) -> None:
        if x1 - x0 < 1e-3 or y1 - y0 < 1e-3 or z1 - z0 < 1e-3:
            return
        c = fam.jitter(self.rng, self.base, 0.03)
        self.meshes.append(box((x1 - x0, y1 - y0, z1 - z0), ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), c))
        if z0 < 1.0:
            self.rects.append((x0, y0, x1, y1))

    def along_x(self, y: float, x0: float, x1: float, openings: list[tuple[float, float]]) -> None:
        """A wall on the line ``y`` from ``x0`` to ``x1``; openings are (centre, width), DOOR_H high."""
        t = WALL_T / 2
        cur = x0
        for c, w in sorted(openings):
            self._piece(cur, y - t, c - w / 2, y + t, 0.0, self.ceiling)
            self._piece(c - w / 2, y - t, c + w / 2, y + t, DOOR_H + 0.06, self.ceiling)
            cur = c + w / 2
        self._piece(cur, y - t, x1, y + t, 0.0, self.ceiling)

    def along_y(self, x: float, y0: float, y1: float, openings: list[tuple[float, float]]) -> None:
        t = WALL_T / 2
        cur = y0
        for c, w in sorted(openings):
            self._piece(x - t, cur, x + t, c - w / 2, 0.0, self.ceiling)
            self._piece(x - t, c - w / 2, x + t, c + w / 2, DOOR_H + 0.06, self.ceiling)
            cur = c + w / 2
        self._piece(x - t, cur, x + t, y1, 0.0, self.ceiling)


def _partition(rng: np.random.Generator, x0: float, x1: float) -> list[float]:
    """Room boundaries from x0 to x1, every room 3.5 to 7 m wide."""
    xs = [x0]
    while x1 - xs[-1] > 7.0:
        xs.append(xs[-1] + float(rng.uniform(3.5, min(6.5, x1 - xs[-1] - 3.5))))
    xs.append(x1)
    return xs


class _Placer:
    """Places object meshes against wall lines, keeping their footprints apart."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.objects: list[SimObject] = []
        self.taken: list[Footprint] = []

    def fits(self, mesh: Mesh, margin: float = 0.08) -> bool:
        fp = Footprint.from_points_xy(mesh.vertices[:, :2])
        grown = Footprint(fp.cx, fp.cy, fp.length + 2 * margin, fp.width + 2 * margin, fp.yaw)
        return all(grown.intersection_area(other) <= 1e-9 for other in self.taken)

    def add(self, kind: str, mesh: Mesh, yaw: float, detectable: bool, force: bool = False) -> bool:
        if not force and not self.fits(mesh):
            return False
        self.objects.append(SimObject(len(self.objects) + 1, kind, detectable, mesh, yaw))
        self.taken.append(Footprint.from_points_xy(mesh.vertices[:, :2]))
        return True

    def on_wall(self, kind: str, local: Mesh, s: float, wall: tuple[str, float, int], detectable: bool = True) -> bool:
        """Stand ``local`` (object frame) at ``s`` along ``wall`` = (axis, coordinate, facing sign)."""
        axis, c, facing = wall
        off = WALL_T / 2 + 0.005
        if axis == "x":  # wall along x at y = c; facing +1 means the object looks to +y
            yaw = 0.0 if facing > 0 else math.pi
            mesh = local.transformed(yaw, s, c + facing * off)
        else:  # wall along y at x = c; facing +1 looks to +x
            yaw = -math.pi / 2 if facing > 0 else math.pi / 2
            mesh = local.transformed(yaw, c + facing * off, s)
        return self.add(kind, mesh, yaw, detectable)


def _local_length(mesh: Mesh) -> float:
    return float(np.ptp(mesh.vertices[:, 0]))


def generate_world(seed: int) -> World:
    """A reproducible floor for ``seed`` (same seed, same building, bit for bit)."""
    rng = np.random.default_rng(seed)
    width = float(rng.uniform(26.0, 46.0))
    lobby_w = float(rng.uniform(8.0, 11.0))
    wc = float(rng.uniform(1.8, 3.0))
    depth = float(rng.uniform(4.0, 5.5))
    height = 2 * depth + wc
    ceiling = float(rng.uniform(2.7, 3.2))
    ys, yn = depth, depth + wc
    walls = _Walls(rng, ceiling)
    placer = _Placer(rng)

    # ---- rooms and their doors
    rooms: list[Room] = []
    south_openings: list[tuple[float, float]] = []
    north_openings: list[tuple[float, float]] = []
    for north, line, openings in ((False, ys, south_openings), (True, yn, north_openings)):
        xs = _partition(rng, lobby_w, width)
        for a, b in itertools.pairwise(xs):
            w = float(rng.uniform(0.9, 1.2))
            cx = float(rng.uniform(a + 0.45 + w / 2, b - 0.45 - w / 2))
            is_open = bool(rng.random() < 0.4)
            openings.append((cx, w + 0.12))
            y0, y1 = (yn, height) if north else (0.0, ys)
            rooms.append(Room(a, b, y0, y1, cx, is_open, north))
            # local +y is the room side
            yaw = 0.0 if north else math.pi
            d_mesh, leaf = fam.door(rng, w, DOOR_H, WALL_T, is_open)
            placer.add("door", d_mesh.transformed(yaw, cx, line), yaw, True, force=True)
            if leaf.n_faces:
                placer.add("door_leaf", leaf.transformed(yaw, cx, line), yaw, False, force=True)
            if b < width - 1e-6:
                walls.along_y(b, y0, y1, [])
    walls.along_x(ys, lobby_w, width, south_openings)
    walls.along_x(yn, lobby_w, width, north_openings)
    walls.along_y(lobby_w, 0.0, ys, [])
    walls.along_y(lobby_w, yn, height, [])

    # ---- outer walls, with a pair of lift doors in the lobby's west wall
    lift_w = float(rng.uniform(1.0, 1.15))
    gap = float(rng.uniform(0.5, 1.2))
    lifts = [height / 2 - (lift_w + gap) / 2, height / 2 + (lift_w + gap) / 2]
    walls.along_x(0.0, 0.0, width, [])
    walls.along_x(height, 0.0, width, [])
    walls.along_y(0.0, 0.0, height, [(c, lift_w + 0.12) for c in lifts])
    walls.along_y(width, 0.0, height, [])
    for c in lifts:
        m, _ = fam.door(rng, lift_w, DOOR_H, WALL_T, False, lift=True)
        placer.add("door", m.transformed(math.pi / 2, 0.0, c), math.pi / 2, True, force=True)

    # ---- corridor walls: safety equipment on both, bench rows on the north wall
    def clear_of_doors(s: float, half: float, openings: list[tuple[float, float]]) -> bool:
        return all(abs(s - c) > half + w / 2 + 0.35 for c, w in openings)

    corridor_walls: list[tuple[tuple[str, float, int], list[tuple[float, float]]]] = [
        (("x", ys, +1), south_openings),
        (("x", yn, -1), north_openings),
    ]
    for wall, openings in corridor_walls:
        s = lobby_w + float(rng.uniform(0.8, 2.5))
        while s < width - 1.0:
            kind = rng.choice(["extinguisher", "evac", "benches", "distractor"], p=[0.35, 0.2, 0.25, 0.2])
            if kind == "benches" and wall[2] > 0:
                kind = "extinguisher"
            group = _group(rng, str(kind))
            total = sum(_local_length(m) for _, m in group) + 0.25 * (len(group) - 1)
            if clear_of_doors(s + total / 2, total / 2, openings):
                cur = s
                for k, m in group:
                    L = _local_length(m)
                    # A row that runs past the corridor's end loses its last pieces (they would stand
                    # outside the building); the random stream is the same either way.
                    if cur + L < width - 0.3:
                        placer.on_wall(k, m, cur + L / 2, wall, k in fam.FAMILIES)
                    cur += L + float(rng.uniform(0.08, 0.35))
                s = cur
            s += float(rng.uniform(2.5, 6.0))

    # ---- lobby: a bench row with bins on the south wall, safety equipment near the lifts
    s = float(rng.uniform(1.0, 2.0))
    for k, m in _group(rng, "benches", n_benches=int(rng.integers(2, 4))):
        L = _local_length(m)
        if s + L < lobby_w - 0.8:
            placer.on_wall(k, m, s + L / 2, ("x", 0.0, +1), True)
        s += L + float(rng.uniform(0.1, 0.3))
    placer.on_wall("fire_extinguisher", fam.fire_extinguisher(rng), lifts[0] - lift_w / 2 - 0.6, ("y", 0.0, +1))
    placer.on_wall("evacuation_box", fam.evacuation_box(rng), float(rng.uniform(1.5, lobby_w - 1.5)), ("x", height, -1))
    for corner in ((0.6, 0.6), (lobby_w - 0.9, height - 0.7)):
        placer.add("plant_pot", fam.plant_pot(rng).transformed(0.0, corner[0], corner[1] - 0.3), 0.0, False)

    # ---- inside open rooms: a bin or an extinguisher on the far wall, a chair
    for room in rooms:
        if not room.door_open:
            continue
        far_y, facing = (room.y1, -1) if room.north else (room.y0, +1)
        kind = "rubbish_bin" if rng.random() < 0.5 else "fire_extinguisher"
        placer.on_wall(
            kind, fam.FAMILIES[kind](rng), float(rng.uniform(room.x0 + 0.8, room.x1 - 0.8)), ("x", far_y, facing)
        )
        cx, _ = room.centre
        placer.on_wall(
            "chair",
            fam.chair(rng),
            float(np.clip(cx + rng.uniform(-1, 1), room.x0 + 0.6, room.x1 - 0.6)),
            ("x", far_y, facing),
            False,
        )

    floor_c = fam.pick(rng, [(0.55, 0.52, 0.48), (0.4, 0.42, 0.45), (0.7, 0.68, 0.6), (0.35, 0.3, 0.28)])
    structure = concat(
        [
            box((width + 2, height + 2, 0.05), (width / 2, height / 2, -0.025), floor_c),
            box((width + 2, height + 2, 0.05), (width / 2, height / 2, ceiling + 0.025), (0.92, 0.92, 0.9)),
            *walls.meshes,
        ]
    )
    la = float(rng.uniform(0, 2 * math.pi))
    light = (0.4 * math.cos(la), 0.4 * math.sin(la), 0.92)
    return World(
        seed, width, height, ceiling, lobby_w, ys, yn, structure, placer.objects, rooms, walls.rects, light,
        float(rng.uniform(0.25, 0.45)),
    )  # fmt: skip


def _group(rng: np.random.Generator, kind: str, n_benches: int | None = None) -> list[tuple[str, Mesh]]:
    """Objects that stand together along a wall, in order along it."""
    if kind == "extinguisher":
        group = [("fire_extinguisher", fam.fire_extinguisher(rng))]
        if rng.random() < 0.5:
            group.append(("fire_hydrant", fam.fire_hydrant(rng)))
        if rng.random() < 0.2:
            group.insert(0, ("fire_extinguisher", fam.fire_extinguisher(rng)))
        return group
    if kind == "evac":
        return [("evacuation_box", fam.evacuation_box(rng))]
    if kind == "benches":
        n = n_benches or int(rng.integers(1, 4))
        group = [("bench", fam.bench(rng)) for _ in range(n)]
        bins = int(rng.choice([0, 1, 2], p=[0.2, 0.5, 0.3]))
        for _ in range(bins):
            group.append(("rubbish_bin", fam.rubbish_bin(rng)))
        return group
    dkind = str(rng.choice(list(fam.DISTRACTORS)))
    return [(dkind, fam.DISTRACTORS[dkind](rng))]
