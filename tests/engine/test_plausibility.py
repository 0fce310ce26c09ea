"""3D rules a detector's appearance cannot fake: where a class stands, and more than one standpoint."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from engine import EventKind, InputError, Registrar, RegistrarConfig, observation_from_points
from engine.footprint import Footprint
from engine.occupancy import OccupancyMap
from engine.registration import LandmarkEvent
from engine.registration.config import MOUNTING
from engine.registration.doorways import Doorways
from engine.synthetic import Box, camera_pose
from tests.engine.scene import WALL, bin_at, view_frame


def _drive(reg: Registrar, world: list[Box], poses: list[np.ndarray]) -> list[LandmarkEvent]:
    events: list[LandmarkEvent] = []
    for k, T in enumerate(poses):
        obs, view, _ = view_frame(world, T, k * 100_000_000)
        events += reg.step(k * 100_000_000, obs, view)
    return events


def _passing(n: int = 12, y: float = 0.0) -> list[np.ndarray]:
    """The robot walks past at 1 m/s (0.1 m a frame at 10 Hz)."""
    return [camera_pose(0.1 * k, y, 0.0) for k in range(n)]


def test_an_object_seen_from_one_standpoint_only_is_never_confirmed() -> None:
    world = [WALL, bin_at(3.0, 0.0, 1)]
    still = Registrar()
    _drive(still, world, [camera_pose(0.0, 0.0, 0.0)] * 30)  # the robot stands still, 3 s
    assert still.landmarks() == [] and len(still.tentative()) == 1
    assert still.stats["held_one_standpoint"] >= 25
    turning = Registrar()  # turning on the spot is one standpoint too
    _drive(turning, world, [camera_pose(0.0, 0.0, 0.01 * k) for k in range(30)])
    assert turning.landmarks() == []
    walking = Registrar()
    events = _drive(walking, world, _passing())
    assert [lm.class_name for lm in walking.landmarks()] == ["rubbish_bin"]
    (created,) = [e for e in events if e.kind is EventKind.CREATED]
    assert created.landmark.n_observations == 4  # confirmed once 0.3 m apart (min_baseline_m), not before
    allowed = Registrar(RegistrarConfig(min_baseline_m=0.0))  # the rule off: 3 of 5 frames, as before
    _drive(allowed, world, [camera_pose(0.0, 0.0, 0.0)] * 3)
    assert len(allowed.landmarks()) == 1


def test_a_wide_bearing_counts_as_a_second_standpoint() -> None:
    """Two positions only 0.3 m apart but 20 degrees apart as seen from the bin: two standpoints."""
    world = [WALL, bin_at(1.5, 0.0, 1)]
    a = math.radians(20)
    poses = [camera_pose(0.0, 0.0, 0.0)] * 3 + [camera_pose(1.5 - 1.5 * math.cos(a), -1.5 * math.sin(a), a)] * 3
    assert math.dist((0, 0), (1.5 - 1.5 * math.cos(a), -1.5 * math.sin(a))) < 0.55
    reg = Registrar(RegistrarConfig(min_baseline_m=0.6))
    _drive(reg, world, poses)
    assert len(reg.landmarks()) == 1
    narrow = Registrar(RegistrarConfig(min_baseline_m=0.6, min_bearing_deg=30.0))
    _drive(narrow, world, poses)
    assert narrow.landmarks() == []


def test_a_bench_on_a_worktop_is_no_bench() -> None:
    """A bench-shaped thing 0.9 m up (a rack on a counter) stays off the map; the same on the floor is mapped."""
    up = Box((3.0, 0.0, 1.1), (0.45, 1.5, 0.4), 0.0, "bench", 1)
    down = Box((3.0, 0.0, 0.25), (0.45, 1.5, 0.5), 0.0, "bench", 1)
    high, low = Registrar(), Registrar()
    _drive(high, [WALL, up], _passing())
    _drive(low, [WALL, down], _passing())
    assert high.landmarks() == [] and high.stats["held_off_floor"] > 0
    assert [lm.class_name for lm in low.landmarks()] == ["bench"] and low.stats["held_off_floor"] == 0
    off = Registrar(RegistrarConfig().with_policy("bench", max_bottom_m=0.0))  # the rule off
    _drive(off, [WALL, up], _passing())
    assert [lm.class_name for lm in off.landmarks()] == ["bench"]


def test_a_door_is_tall() -> None:
    """A door-like panel 0.8 m tall (a cupboard front) is no door; a 2 m one at the floor is."""
    low_panel = Box((3.0, 0.0, 0.4), (0.06, 0.9, 0.8), 0.0, "door", 1)
    door = Box((3.0, 0.0, 1.0), (0.06, 0.9, 2.0), 0.0, "door", 1)
    poses = [camera_pose(0.1 * k - 1.0, 0.0, 0.0) for k in range(12)]  # from 4 m: the whole door is in view
    short, tall = Registrar(), Registrar()
    _drive(short, [WALL, low_panel], poses)
    _drive(tall, [WALL, door], poses)
    assert short.landmarks() == [] and short.stats["held_too_low"] > 0
    assert [lm.class_name for lm in tall.landmarks()] == ["door"]
    assert tall.landmarks()[0].z_max >= MOUNTING["door"][1]


def test_imported_points_pass_the_standpoint_rule_and_rules_are_validated() -> None:
    reg = Registrar()
    rng = np.random.default_rng(1)
    for k in range(3):
        pts = np.column_stack([rng.uniform(-0.2, 0.2, 80) + 2, rng.uniform(-0.2, 0.2, 80), rng.uniform(0, 0.7, 80)])
        reg.step(k, [observation_from_points("rubbish_bin", pts, k)])
    assert len(reg.landmarks()) == 1  # no camera, no standpoint to judge
    with pytest.raises(InputError, match="min_baseline_m"):
        RegistrarConfig(min_baseline_m=-1.0)
    with pytest.raises(InputError, match="max_bottom_m"):
        RegistrarConfig().with_policy("bench", max_bottom_m=5.0)


def test_a_real_living_room_gives_no_landmark_even_at_a_low_threshold(fixtures: Path) -> None:
    """The five real redwood frames (a living room: a sofa, a table, shelves, none of our classes), replayed six
    times as a robot looking around: at score 0.3, far below the model's thresholds, the model finds benches,
    doors and a hydrant in them; without the 3D rules some become landmarks, with them none does."""
    from engine.detect.onnx_detector import load_detector
    from engine.io import load_rgbd_folder
    from engine.observation import extract_observations
    from engine.registration import View
    from engine.transforms import transform_from_xyz_rpy

    K, it = load_rgbd_folder(fixtures / "redwood-rgbd")
    frames = list(it)
    up = transform_from_xyz_rpy(0, 0, 0, math.pi / 2, 0.0, 0.0)  # Open3D's y-up world to the map's z-up
    poses = [up @ f.T_world_camera for f in frames]
    heights = np.concatenate([(T[:3, :3] @ K.backproject_image(f.depth_m, 4).T)[2] + T[2, 3] for f, T in
                              zip(frames, poses, strict=True)])  # fmt: skip
    floor = float(np.percentile(heights, 1))
    for T in poses:
        T[2, 3] -= floor
    det = load_detector("model", threads=1)
    det.conf, det.class_conf = 0.3, {}
    detections = [det(f.color) for f in frames]
    assert sum(len(d) for d in detections) >= 20
    plain = Registrar(RegistrarConfig(min_baseline_m=0.0).with_all_policies(max_bottom_m=0.0, min_top_m=0.0))
    ruled = Registrar()
    for rep in range(6):
        for f, T, d in zip(frames, poses, detections, strict=True):
            obs, _ = extract_observations(d, f.depth_m, K, T, rep * 10 + f.index)
            for reg in (plain, ruled):
                reg.step(rep * 10 + f.index, obs, View(K, T, f.depth_m))
    assert len(plain.landmarks()) >= 1, "the model no longer errs on these frames: pick a lower score"
    assert ruled.landmarks() == []
    assert ruled.stats["held_too_low"] + ruled.stats["held_one_standpoint"] + ruled.stats["held_off_floor"] > 0


def _wall_grid() -> OccupancyMap:
    """The scene's map: x -1..7 m, y -5..5 m at 5 cm, the wall at x = 6 m (0.1 m thick) occupied."""
    res = 0.05
    data = np.zeros((200, 160), np.int8)
    data[round((-4.0 + 5) / res):round((4.0 + 5) / res), round((5.95 + 1) / res):round((6.05 + 1) / res)] = 100
    return OccupancyMap(data, res, (-1.0, -5.0, 0.0))


@pytest.mark.parametrize("kind", ["fire_hydrant", "evacuation_box"])
def test_a_cabinet_hangs_on_a_wall(kind: str) -> None:
    """A hydrant cabinet (or an evacuation box) on the wall is mapped; the same 2.3 m out in the room (a cabinet
    front, a display) is held off the map where the registrar knows the building's map, and mapped where it does
    not (no map, or the rule off)."""
    on_wall = Box((5.85, 0.3, 1.1), (0.2, 0.7, 0.8), 0.0, kind, 1)
    in_room = Box((3.6, 0.3, 1.1), (0.2, 0.7, 0.8), 0.0, kind, 1)
    doorways = Doorways(_wall_grid())
    assert doorways.wall_distance(Footprint(5.85, 0.3, 0.7, 0.2, math.pi / 2)) <= 0.15
    assert doorways.wall_distance(Footprint(3.6, 0.3, 0.7, 0.2, math.pi / 2)) > 2.0
    walls, room = Registrar(None, doorways), Registrar(None, doorways)
    _drive(walls, [WALL, on_wall], _passing())
    _drive(room, [WALL, in_room], _passing())
    assert [lm.class_name for lm in walls.landmarks()] == [kind] and walls.stats["held_off_wall"] == 0
    assert room.landmarks() == [] and room.stats["held_off_wall"] > 0
    blind = Registrar()  # no occupancy map: no wall to check against
    _drive(blind, [WALL, in_room], _passing())
    assert [lm.class_name for lm in blind.landmarks()] == [kind]
    off = Registrar(RegistrarConfig().with_policy(kind, max_wall_m=0.0), doorways)
    _drive(off, [WALL, in_room], _passing())
    assert [lm.class_name for lm in off.landmarks()] == [kind]
    assert MOUNTING[kind][2] == RegistrarConfig().policy(kind).max_wall_m > 0


def test_where_the_map_cannot_tell_no_cabinet_is_held() -> None:
    """A map without walls, or a cabinet beyond the map's edge (a partial map): no wall distance, and the cabinet
    is mapped as without a map."""
    empty = Doorways(OccupancyMap(np.zeros((20, 20), np.int8), 0.05, (0.0, 0.0, 0.0)))
    assert empty.wall_distance(Footprint(0.5, 0.5, 0.2, 0.2, 0.0)) is None
    assert Doorways(_wall_grid()).wall_distance(Footprint(50.0, 50.0, 0.2, 0.2, 0.0)) is None  # off the map
    data = _wall_grid().data[:, :60].copy()  # x -1..2 m: the room's far end not mapped yet
    data[:4, :] = 100  # a wall along y = -5 m that it did map
    partial = OccupancyMap(data, 0.05, (-1.0, -5.0, 0.0))
    in_room = Box((3.6, 0.3, 1.1), (0.2, 0.7, 0.8), 0.0, "fire_hydrant", 1)
    reg = Registrar(None, Doorways(partial))
    _drive(reg, [WALL, in_room], _passing())
    assert [lm.class_name for lm in reg.landmarks()] == ["fire_hydrant"] and reg.stats["held_off_wall"] == 0
    with pytest.raises(InputError, match="max_wall_m"):
        RegistrarConfig().with_policy("fire_hydrant", max_wall_m=-1.0)
