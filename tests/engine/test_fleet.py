"""Several robots mapping one registrar at once: confirmation and expiry count each robot's own frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine import Registrar
from engine.eval import EvalConfig, run_building
from engine.eval.harness import fleet, thin
from engine.registration import Landmark
from engine.sim import RobotConfig, generate_world, make_run, noise_preset
from engine.synthetic import Box, camera_pose
from tests.engine.scene import bin_at, view_frame

WORLD = [Box((6.0, 0.0, 1.5), (0.1, 16.0, 3.0)), bin_at(3.0, 6.0, 1), bin_at(3.0, -6.0, 2), bin_at(3.0, 0.0, 3)]
# Each robot sees what no other sees at the same time (robots elsewhere on the floor): robot1 watches bin 1; robot2
# watches bin 2, then turns to bin 3 from the right; robot3 watches bin 3 from the left.
ROUTES = {
    "robot1": [camera_pose(0.1 * k, 6.0, 0.0) for k in range(16)],
    "robot2": [camera_pose(0.1 * k, -6.0, 0.0) for k in range(8)]
    + [camera_pose(0.5 + 0.1 * k, -1.0, 0.35) for k in range(8)],
    "robot3": [camera_pose(0.1 * k, 1.0, -0.3) for k in range(16)],
}


def _step(reg: Registrar, robot: str, k: int) -> None:
    stamp = k * 100_000_000
    obs, view, _ = view_frame(WORLD, ROUTES[robot][k], stamp)
    reg.step(stamp, obs, view, source=robot)


def _same(a: list[Landmark], b: list[Landmark], tol_m: float) -> bool:
    if sorted(lm.class_name for lm in a) != sorted(lm.class_name for lm in b):
        return False
    return all(min(math.dist(x.position[:2], y.position[:2]) for y in b) <= tol_m for x in a)


def test_robots_streaming_at_once_map_what_they_map_one_after_another() -> None:
    sequential = Registrar()
    for robot, route in ROUTES.items():
        for k in range(len(route)):
            _step(sequential, robot, k)
    together = Registrar()
    for k in range(16):  # frame by frame, round robin
        for robot in ROUTES:
            _step(together, robot, k)
    seq, tog = sequential.landmarks(), together.landmarks()
    assert len(seq) == 3  # bin 3, seen by two robots from two sides, is one landmark
    assert _same(tog, seq, 0.1) and len(tog) == len(seq)
    for x, y in ((3.0, 6.0), (3.0, -6.0), (3.0, 0.0)):
        assert min(math.dist(lm.position[:2], (x, y)) for lm in tog) < 0.1


def test_a_robot_elsewhere_never_expires_or_misses_a_track() -> None:
    """robot1 sees bin 1 in every other of its frames; robot2, far away, streams ten frames between each. In the
    map's frame count bin 1 is hit once in 11 frames; in robot1's own, 1 in 2: it is confirmed and never missed."""
    reg = Registrar()
    away1 = camera_pose(0.0, 6.0, math.pi)  # robot1 between its looks at bin 1
    away2 = camera_pose(0.0, -6.0, math.pi)  # robot2 looks away, at nothing
    for k in range(12):
        stamp = k * 100_000_000
        if k % 2 == 0:
            _step(reg, "robot1", k)
        else:
            obs, view, _ = view_frame(WORLD, away1, stamp)
            assert obs == []
            reg.step(stamp, obs, view, source="robot1")
        for j in range(10):
            obs, view, _ = view_frame(WORLD, away2, stamp + j)
            assert obs == []
            reg.step(stamp + j, obs, view, source="robot2")
    lms = reg.landmarks()
    assert [lm.class_name for lm in lms] == ["rubbish_bin"]
    assert math.dist(lms[0].position[:2], (3.0, 6.0)) < 0.1
    assert lms[0].n_missed == 0


def test_a_silent_robots_tentative_track_expires() -> None:
    reg = Registrar()
    _step(reg, "robot1", 0)  # one sighting, then robot1 goes quiet
    assert reg.tentative()
    empty = camera_pose(0.0, -6.0, math.pi)
    for k in range(200):
        obs, view, _ = view_frame(WORLD, empty, k)
        reg.step(k, obs, view, source="robot2")
        if not reg.tentative():
            break
    assert reg.tentative() == [] and reg.landmarks() == []


def test_fleet_cuts_the_patrol_into_stretches_that_start_together() -> None:
    run = make_run(generate_world(1), RobotConfig(width=64, height=48), noise_preset("none"), 1)
    frames = list(run.frames(shade=False, max_frames=30))
    out = list(fleet(frames, 3))
    assert len(out) == 30
    by_robot: dict[str, list[int]] = {}
    for robot, f in out:
        by_robot.setdefault(robot, []).append(f.index)
    assert by_robot == {"robot1": list(range(10)), "robot2": list(range(10, 20)), "robot3": list(range(20, 30))}
    stamps = [f.stamp_ns for _, f in out]
    assert stamps == sorted(stamps)
    firsts = [next(f for r, f in out if r == name) for name in ("robot1", "robot2", "robot3")]
    assert max(f.stamp_ns for f in firsts) - min(f.stamp_ns for f in firsts) < 200_000_000
    for _, f in out:  # each frame's pose can be looked up from the edges its robot has received
        assert min(e.stamp_ns for e in f.tf) <= f.stamp_ns or f.index not in (0, 10, 20)
    kept = list(thin(frames, 5))
    assert [f.index for f in kept] == [0, 5, 10, 15, 20, 25]
    assert sum(len(f.tf) for f in kept) == sum(len(f.tf) for f in frames[:26])


def test_eval_refuses_bad_robot_counts_and_frame_steps() -> None:
    from engine import InputError

    with pytest.raises(InputError, match="robots"):
        EvalConfig(robots=0)
    with pytest.raises(InputError, match="every"):
        EvalConfig(every=0)


@pytest.mark.slow
def test_three_robots_at_once_map_building_one_as_one_robot_does() -> None:
    """Building 1's patrol cut into three stretches: one robot after another, and three robots at once."""
    cfg = EvalConfig(seeds=(1,), methods=("semmap",), max_frames=450, workers=1)
    one = run_building(1, cfg)["methods"]["semmap"]["overall"]
    three = run_building(1, EvalConfig(seeds=(1,), methods=("semmap",), max_frames=450, workers=1, robots=3))
    m = three["methods"]["semmap"]["overall"]
    assert three["robots"] == 3 and three["frames"] == 450
    assert one["gt_objects"] >= 5 and m["gt_objects"] == one["gt_objects"]
    assert m["oversegmented"] == 0
    assert m["f1"] >= one["f1"] - 0.05, (m, one)
    assert m["true_positives"] >= 0.9 * one["true_positives"]


def test_interleaved_building_frames_agree_with_the_sequential_run() -> None:
    """The three-stretch case in one process, fed straight to two registrars."""
    from engine import extract_observations
    from engine.registration import View
    from engine.sim.noise import oracle_detect
    from engine.tf import TransformBuffer

    world = generate_world(1)
    run = make_run(world, RobotConfig(width=160, height=120), noise_preset("none"), 1)
    frames = list(run.frames(shade=False, max_frames=300))
    classes = {o.id: o.kind for o in world.objects if o.detectable}
    noise = noise_preset("none")
    K = run.intrinsics

    def feed(reg: Registrar, stream: list[tuple[str, object]]) -> None:
        buffers: dict[str, TransformBuffer] = {}
        rng = np.random.default_rng(0)
        for robot, f in stream:
            buf = buffers.get(robot)
            if buf is None:
                buf = buffers[robot] = TransformBuffer(cache_ns=30_000_000_000)
                buf.add("base_link", "camera_optical", 0, run.T_base_camera, static=True)
            for e in f.tf:  # type: ignore[attr-defined]
                buf.add(e.parent, e.child, e.stamp_ns, e.T)
            T = buf.lookup("map", "camera_optical", f.stamp_ns)  # type: ignore[attr-defined]
            det = oracle_detect(f.instance_ids, classes, noise.detector, rng, set())  # type: ignore[attr-defined]
            obs, _ = extract_observations(det, f.depth_m, K, T, f.stamp_ns)  # type: ignore[attr-defined]
            reg.step(f.stamp_ns, obs, View(K, T, f.depth_m), source=robot)  # type: ignore[attr-defined]

    together = list(fleet(frames, 3))
    one_after_another = sorted(together, key=lambda rf: rf[1].index)  # robot1's stretch, then robot2's, then 3's
    seq, tog = Registrar(), Registrar()
    feed(seq, one_after_another)  # type: ignore[arg-type]
    feed(tog, together)  # type: ignore[arg-type]
    assert len(seq.landmarks()) >= 3
    assert len(tog.landmarks()) == len(seq.landmarks())
    assert _same(tog.landmarks(), seq.landmarks(), 0.1)


def test_two_landmarks_that_come_to_overlap_are_merged() -> None:
    """Two robots saw one bin from two sides at once and confirmed a partial footprint each; a later sighting of the
    whole bin shows them to be one object: the younger joins the older (off: both stay)."""
    from dataclasses import replace as _replace

    from engine import RegistrarConfig, observation_from_points

    rng = np.random.default_rng(3)

    def bin_points(x0: float, x1: float) -> np.ndarray:
        n = 120
        return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.0, 0.7, n)])

    regs = {on: Registrar(_replace(RegistrarConfig(), merge_confirmed=on)) for on in (True, False)}
    for reg in regs.values():
        for k in range(3):
            reg.step(k, [observation_from_points("rubbish_bin", bin_points(-0.5, -0.3), k)], source="robot1")
            reg.step(k, [observation_from_points("rubbish_bin", bin_points(0.0, 0.2), k)], source="robot2")
        assert len(reg.landmarks()) == 2
        for k in range(3, 6):
            reg.step(k, [observation_from_points("rubbish_bin", bin_points(-0.5, 0.2), k)], source="robot1")
    (merged,) = regs[True].landmarks()
    assert merged.id == 1 and merged.footprint.length > 0.6
    assert len(regs[False].landmarks()) == 2
