"""Behaviour of the whole engine path (render -> observe -> register) on exact box worlds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from engine import EventKind, Footprint, InputError, Registrar, RegistrarConfig, TransformBuffer, extract_observations
from engine.observation import Observation
from engine.synthetic import Box, camera_pose, oracle_detections, render
from engine.transforms import transform_from_xyz_rpy
from tests.engine.scene import K_SMALL, ONE_PLACE, WALL, arc, bin_at, drive, view_frame


def _shifted(obs: Observation, dy: float) -> Observation:
    """``obs`` moved ``dy`` metres sideways (points, centroid and footprint)."""
    fp = obs.footprint
    return replace(
        obs,
        points_map=obs.points_map + np.float32([0.0, dy, 0.0]),
        centroid=obs.centroid + np.array([0.0, dy, 0.0]),
        footprint=Footprint(fp.cx, fp.cy + dy, fp.length, fp.width, fp.yaw),
    )


def test_two_views_of_one_bin_make_one_landmark() -> None:
    world = [WALL, bin_at(3.0, 0.2, 1)]
    reg = Registrar()
    # Two different viewpoints: from the left, then from the right of the bin.
    poses = [camera_pose(0.0, 1.0, -0.3)] * 4 + [camera_pose(0.5, -1.0, 0.35)] * 4
    events = drive(reg, world, poses)
    lms = reg.landmarks()
    assert len(lms) == 1
    assert lms[0].class_name == "rubbish_bin"
    assert lms[0].n_observations == 8
    assert math.dist(lms[0].position[:2], (3.0, 0.2)) < 0.1
    assert sum(e.kind is EventKind.CREATED for e in events) == 1


def test_bins_half_a_metre_apart_stay_two() -> None:
    world = [WALL, bin_at(3.0, -0.25, 1), bin_at(3.0, 0.25, 2)]
    reg = Registrar()
    drive(reg, world, arc(10))
    lms = reg.landmarks()
    assert len(lms) == 2
    ys = sorted(lm.position[1] for lm in lms)
    assert abs(ys[0] + 0.25) < 0.08 and abs(ys[1] - 0.25) < 0.08
    for lm in lms:
        assert lm.footprint.length < 0.6  # neither swallowed its neighbour


def test_bin_seen_alone_first_does_not_swallow_its_neighbour() -> None:
    a, b = bin_at(3.0, -0.25, 1), bin_at(3.0, 0.25, 2)
    reg = Registrar(ONE_PLACE)
    drive(reg, [WALL, a], arc(6))  # only bin 1 exists (is detected) at first
    drive(reg, [WALL, a, b], arc(6), start_ns=10**9)
    assert len(reg.landmarks()) == 2


def test_one_frame_false_positive_never_registers() -> None:
    world = [WALL, bin_at(3.0, 0.0, 1)]
    reg = Registrar()
    poses = arc(12)
    events = []
    for k, T in enumerate(poses):
        obs, view, _ = view_frame(world, T, k * 100_000_000)
        if k == 5:  # one phantom bench, one frame only
            ghost_world = [WALL, Box((2.0, -1.0, 0.25), (1.5, 0.45, 0.5), 0.0, "bench", 9)]
            ghost, _, _ = view_frame(ghost_world, T, k * 100_000_000)
            obs = obs + [o for o in ghost if o.class_name == "bench"]
            assert any(o.class_name == "bench" for o in obs)
        events += reg.step(k * 100_000_000, obs, view)
    assert [lm.class_name for lm in reg.landmarks()] == ["rubbish_bin"]
    assert not any(e.landmark.class_name == "bench" for e in events)
    assert reg.tentative() == []  # the phantom's track expired


def test_removed_object_is_retired() -> None:
    bin1 = bin_at(3.0, 0.0, 1)
    reg = Registrar(ONE_PLACE)
    drive(reg, [WALL, bin1], arc(6))
    assert len(reg.landmarks()) == 1
    events = drive(reg, [WALL], arc(20), start_ns=10**9)  # the bin is gone; the wall behind shows through
    assert reg.landmarks() == []
    retired = [e for e in events if e.kind is EventKind.RETIRED]
    assert len(retired) == 1 and retired[0].landmark.id == 1
    assert [lm.id for lm in reg.landmarks(include_retired=True)] == [1]


def test_occluded_landmark_is_not_retired() -> None:
    bin1 = bin_at(3.0, 0.0, 1)
    reg = Registrar(ONE_PLACE)
    drive(reg, [WALL, bin1], arc(6))
    # A person-sized occluder stands between camera and bin: no detection, but no negative evidence.
    occluder = Box((1.8, 0.0, 0.9), (0.4, 1.2, 1.8))
    drive(reg, [WALL, bin1, occluder], arc(20), start_ns=10**9)
    lms = reg.landmarks()
    assert len(lms) == 1 and lms[0].n_missed == 0


def test_landmark_out_of_view_is_not_retired() -> None:
    reg = Registrar(ONE_PLACE)
    drive(reg, [WALL, bin_at(3.0, 0.0, 1)], arc(6))
    away = [camera_pose(0.0, 0.0, math.pi)] * 20  # looking the other way
    drive(reg, [WALL, bin_at(3.0, 0.0, 1)], away, start_ns=10**9, detect=False)
    assert len(reg.landmarks()) == 1


def test_pose_is_taken_at_image_stamp() -> None:
    """The robot drives at 1 m/s; TF arrives at 10 Hz; the image is stamped between two samples."""
    world = [WALL, bin_at(3.0, 0.0, 1)]
    buf = TransformBuffer()
    T_base_camera = transform_from_xyz_rpy(0.1, 0.0, 1.1, 0.0, 0.15, 0.0) @ camera_pose(0, 0, 0, height=0.0, pitch=0.0)
    buf.add("base_link", "camera_optical", 0, T_base_camera, static=True)
    buf.add("map", "odom", 0, np.eye(4), static=True)
    for k in range(11):
        buf.add("odom", "base_link", k * 100_000_000, transform_from_xyz_rpy(k * 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    stamp = 450_000_000  # robot truly at x = 0.45
    true_T = transform_from_xyz_rpy(0.45, 0, 0, 0, 0, 0) @ T_base_camera
    depth, ids = render(world, K_SMALL, true_T)
    det = oracle_detections(ids, world)
    at_stamp = buf.lookup("map", "camera_optical", stamp)
    latest = buf.lookup("map", "camera_optical", 1_000_000_000)
    obs_ok, _ = extract_observations(det, depth, K_SMALL, at_stamp, stamp)
    obs_latest, _ = extract_observations(det, depth, K_SMALL, latest, stamp)
    np.testing.assert_allclose(at_stamp, true_T, atol=1e-9)
    obs_true, _ = extract_observations(det, depth, K_SMALL, true_T, stamp)
    np.testing.assert_allclose(obs_ok[0].centroid, obs_true[0].centroid, atol=1e-6)
    shift = obs_latest[0].centroid - obs_true[0].centroid
    assert abs(shift[0] - 0.55) < 0.03  # what "latest TF" does: the bin lands 0.55 m too far


def test_confirmation_rule_is_configurable_per_class() -> None:
    world = [WALL, bin_at(3.0, 0.0, 1)]
    strict = ONE_PLACE.with_policy("rubbish_bin", confirm_hits=5, confirm_window=5)
    reg = Registrar(strict)
    drive(reg, world, arc(4))
    assert reg.landmarks() == []
    drive(reg, world, arc(1), start_ns=10**9)
    assert len(reg.landmarks()) == 1


def test_state_round_trip_keeps_ids_and_registers_nothing_twice() -> None:
    world = [WALL, bin_at(3.0, -0.6, 1), bin_at(3.0, 0.6, 2)]
    reg = Registrar()
    drive(reg, world, arc(8))
    before = {lm.id: lm for lm in reg.landmarks()}
    assert len(before) == 2
    restored = Registrar.from_state(reg.export_state())
    assert {lm.id for lm in restored.landmarks()} == set(before)
    for lm in restored.landmarks():
        assert math.dist(lm.position[:2], before[lm.id].position[:2]) < 0.01
    events = drive(restored, [*world, bin_at(4.5, 1.5, 3)], arc(8), start_ns=10**9)
    ids = sorted(lm.id for lm in restored.landmarks())
    assert ids == [1, 2, 3]  # the new bin gets a fresh id, the old ones are matched
    assert [e.landmark.id for e in events if e.kind is EventKind.CREATED] == [3]


def test_fused_footprint_recovers_the_object_size() -> None:
    """Views from both sides: the fused rectangle is close to the box's.

    The far end of a low bench is seen at a grazing angle, where mask erosion costs the most, so
    the length stays about 10 % short; the width is recovered.
    """
    bench = Box((3.0, 0.0, 0.25), (1.6, 0.5, 0.5), 0.0, "bench", 1)
    reg = Registrar()
    poses = [camera_pose(0.8, y, a) for y, a in ((-1.5, 0.5), (-0.5, 0.2), (0.5, -0.2), (1.5, -0.5))] * 3
    drive(reg, [WALL, bench], poses)
    (lm,) = reg.landmarks()
    assert abs(lm.footprint.length - 1.6) < 0.2 and abs(lm.footprint.width - 0.5) < 0.06
    assert lm.footprint.iou(Footprint(3.0, 0.0, 1.6, 0.5, 0.0)) > 0.8


def test_misses_from_a_side_it_was_never_detected_from_do_not_retire_it() -> None:
    """Detected head-on from x < 3 only; then, gone, seen only from 60 degrees off that direction. By default
    that is no evidence (a detector misses objects at angles it never detected them from); with
    ``miss_view_cos=-1`` it is, and the landmark is retired. Seen head-on, it is retired either way (above)."""
    world = [WALL, bin_at(3.0, 0.0, 1)]
    a = math.radians(60)
    side = [camera_pose(3.0 - 1.6 * math.cos(a), -1.6 * math.sin(a), a)]
    regs = {cos: Registrar(replace(ONE_PLACE, miss_view_cos=cos)) for cos in (0.7, -1.0)}
    for reg in regs.values():
        drive(reg, world, arc(6))
        assert len(reg.landmarks()) == 1
        drive(reg, [WALL], side * 20, start_ns=10**9)
    assert len(regs[0.7].landmarks()) == 1 and regs[0.7].landmarks()[0].n_missed == 0
    assert regs[-1.0].landmarks() == []
    with pytest.raises(InputError, match="miss_view_cos"):
        RegistrarConfig(miss_view_cos=1.5)


def test_a_weak_detection_on_a_landmark_is_no_miss() -> None:
    """A bin mapped, then seen 20 frames more with its detections given only as weak evidence (below the class's
    threshold, as a detector's score falls when the robot comes close): it stays, not once counted as missed.
    Without them those frames retire it; weak evidence of another class, or elsewhere, does not keep it either."""
    world = [WALL, bin_at(3.0, 0.0, 1)]
    poses = arc(20)
    kept, retired, other, away = (Registrar(ONE_PLACE) for _ in range(4))
    for reg in (kept, retired, other, away):
        drive(reg, world, arc(6))
        assert len(reg.landmarks()) == 1
    for k, T in enumerate(poses):
        stamp = 10**9 + k * 100_000_000
        obs, view, _ = view_frame(world, T, stamp)
        assert len(obs) == 1
        kept.step(stamp, [], view, weak=obs)
        retired.step(stamp, [], view)
        other.step(stamp, [], view, weak=[replace(o, class_name="bench") for o in obs])
        away.step(stamp, [], view, weak=[_shifted(o, 1.0) for o in obs])
    assert len(kept.landmarks()) == 1 and kept.landmarks()[0].n_missed == 0
    assert kept.landmarks()[0].n_observations == 6  # weak evidence adds no observation
    assert retired.landmarks() == [] and other.landmarks() == [] and away.landmarks() == []
    assert kept.tentative() == []  # nor does it start a track


def test_sparse_confirmation_maps_a_bin_detected_in_scattered_frames() -> None:
    """A bin detected strongly in every sixth frame only, weakly in the others: never 3 of 5, so the default rule
    never maps it. With confirm_total 4 and the weak detections it is mapped on its fourth strong detection; without
    the weak ones its track expires between detections and it is not; a weak detection of another class is no help."""
    world = [WALL, bin_at(3.0, 0.0, 1)]
    sparse = RegistrarConfig().with_policy("rubbish_bin", confirm_total=4)
    plain, fed, starved, other = Registrar(), Registrar(sparse), Registrar(sparse), Registrar(sparse)
    for k, T in enumerate(arc(24)):
        stamp = k * 100_000_000
        obs, view, _ = view_frame(world, T, stamp)
        assert len(obs) == 1
        strong, weak = (obs, []) if k % 6 == 0 else ([], obs)
        plain.step(stamp, strong, view, weak=weak)
        fed.step(stamp, strong, view, weak=weak)
        starved.step(stamp, strong, view)
        other.step(stamp, strong, view, weak=[replace(o, class_name="bench") for o in weak])
        if k == 17:  # three strong detections so far
            assert fed.landmarks() == [] and len(fed.tentative()) == 1
    assert plain.landmarks() == [] and starved.landmarks() == [] and other.landmarks() == []
    (lm,) = fed.landmarks()
    assert lm.n_observations == 4 and math.dist(lm.position[:2], (3.0, 0.0)) < 0.1
    with pytest.raises(InputError, match="confirm_total"):
        RegistrarConfig().with_policy("rubbish_bin", confirm_total=65)


def test_one_object_under_two_names_keeps_the_name_it_is_given_most() -> None:
    """A bin seen 12 frames as a bin, then 4 frames the detector calls it a fire extinguisher (a landmark of its
    own), then as a bin again: with class_conflict_overlap the extinguisher landmark is retired when the bin is seen
    again; without it both stay. An extinguisher 1 m away, or one seen as often as the bin, is another object."""
    world = [WALL, bin_at(3.0, 0.0, 1)]
    assert RegistrarConfig().class_conflict_overlap == 0  # off by default
    rule = replace(ONE_PLACE, class_conflict_overlap=0.8)
    on, off, away, even = Registrar(rule), Registrar(ONE_PLACE), Registrar(rule), Registrar(rule)
    for reg in (on, off, away):
        drive(reg, world, arc(12))
    drive(even, world, arc(4))
    events: dict[int, list] = {id(r): [] for r in (on, off, away, even)}
    for k, T in enumerate(arc(4, x0=0.3)):
        stamp = 2 * 10**9 + k * 100_000_000
        obs, view, _ = view_frame(world, T, stamp)
        ext = [replace(o, class_name="fire_extinguisher") for o in obs]
        for reg in (on, off, even):
            reg.step(stamp, ext, view)
        away.step(stamp, [_shifted(o, 1.0) for o in ext], view)
    for reg in (on, off, away, even):
        assert sorted(lm.class_name for lm in reg.landmarks()) == ["fire_extinguisher", "rubbish_bin"]
    for k, T in enumerate(arc(3, x0=0.5)):
        stamp = 3 * 10**9 + k * 100_000_000
        obs, view, _ = view_frame(world, T, stamp)
        for reg in (on, off, away, even):
            events[id(reg)] += reg.step(stamp, obs, view)
    assert [lm.class_name for lm in on.landmarks()] == ["rubbish_bin"]
    (gone,) = [e for e in events[id(on)] if e.kind is EventKind.RETIRED]
    assert gone.reason == "class_conflict" and gone.landmark.class_name == "fire_extinguisher"
    assert on.stats["class_conflicts"] == 1
    for reg in (off, away, even):
        assert sorted(lm.class_name for lm in reg.landmarks()) == ["fire_extinguisher", "rubbish_bin"]
    with pytest.raises(InputError, match="class_conflict"):
        replace(RegistrarConfig(), class_conflict_ratio=0.5)


def _bin_points(x: float, y: float, rng: np.random.Generator, n: int = 300, half: float = 0.17) -> np.ndarray:
    return np.column_stack([rng.uniform(-half, half, n) + x, rng.uniform(-half, half, n) + y, rng.uniform(0, 0.7, n)])


def test_bins_side_by_side_seen_as_one_first_become_two_once_seen_apart() -> None:
    """A detector's first masks of two bins 0.45 m apart span both: the first landmark covers both bins. Later
    frames show each bin in a mask of its own. Without ``apart_m`` every track of the second bin joins the first
    landmark as its duplicate; with it, a track seen apart from the landmark's sightings in two frames becomes the
    second landmark. One bin detected twice in a frame (two halves 0.12 m apart) stays one landmark either way."""
    from engine import observation_from_points

    rng = np.random.default_rng(7)
    apart = RegistrarConfig().with_policy("rubbish_bin", apart_m=0.3)
    assert RegistrarConfig().policy("rubbish_bin").apart_m == 0.3  # the default for bins
    off = Registrar(RegistrarConfig().with_policy("rubbish_bin", apart_m=0))
    on, halves = Registrar(apart), Registrar(apart)
    stamp = 0
    for _ in range(4):  # one mask over both bins
        stamp += 100_000_000
        both = np.vstack([_bin_points(3.0, 0.0, rng), _bin_points(3.45, 0.0, rng)])
        for reg in (off, on):
            reg.step(stamp, [observation_from_points("rubbish_bin", both, stamp)], None)
    assert len(off.landmarks()) == len(on.landmarks()) == 1
    for _ in range(8):  # a mask per bin
        stamp += 100_000_000
        obs = [observation_from_points("rubbish_bin", _bin_points(x, 0.0, rng), stamp) for x in (3.0, 3.45)]
        for reg in (off, on):
            reg.step(stamp, obs, None)
        left, right = _bin_points(2.94, 0.0, rng, half=0.1), _bin_points(3.06, 0.0, rng, half=0.1)
        halves.step(stamp, [observation_from_points("rubbish_bin", p, stamp) for p in (left, right)], None)
    assert len(off.landmarks()) == 1 and off.stats["merged"] >= 1
    xs = sorted(lm.position[0] for lm in on.landmarks())
    # one landmark for each bin; the first keeps the points of both and lies between them, nearer its own
    assert len(xs) == 2 and abs(xs[0] - 3.0) < 0.1 and abs(xs[1] - 3.45) < 0.25
    assert len(halves.landmarks()) == 1
