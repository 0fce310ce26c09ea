"""The simulator: reproducible buildings, exact ground truth, planar depth, a patrol in free space."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest

from engine import InputError
from engine.camera import CameraIntrinsics
from engine.classes import CLASSES
from engine.sim import NoiseConfig, RobotConfig, generate_world, make_run, noise_preset, oracle_detect, patrol
from engine.sim.noise import DepthNoise, corrupt_depth
from engine.sim.render import Renderer
from engine.sim.robot import T_from_xyyaw, tf_chain
from engine.transforms import transform_points

SEEDS = (1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def worlds():  # type: ignore[no-untyped-def]
    return {s: generate_world(s) for s in SEEDS}


def test_same_seed_same_building_other_seed_other_building() -> None:
    a, b, c = generate_world(7), generate_world(7), generate_world(8)
    np.testing.assert_array_equal(a.structure.vertices, b.structure.vertices)
    assert [o.kind for o in a.objects] == [o.kind for o in b.objects]
    assert a.width != c.width


def test_every_seed_builds_a_sane_floor() -> None:
    for seed in range(60):
        w = generate_world(seed)
        widths = [r.x1 - r.x0 for r in w.rooms]
        assert min(widths) >= 3.5 - 1e-9 and max(widths) <= 7.0 + 1e-9, seed
        assert all(r.x0 + 0.4 < r.door_x < r.x1 - 0.4 for r in w.rooms), seed
        assert len(w.ground_truth()) >= 10, seed


def test_buildings_have_realistic_sizes_and_every_class(worlds) -> None:  # type: ignore[no-untyped-def]
    kinds = set()
    close_pairs = 0
    for w in worlds.values():
        assert 20 <= w.width <= 60 and 1.8 <= w.corridor_y1 - w.corridor_y0 <= 3.0
        gt = w.ground_truth()
        kinds |= {g.class_name for g in gt}
        for g, h in combinations(gt, 2):
            if (
                g.class_name == h.class_name
                and math.dist(g.position[:2], h.position[:2]) < 1.5
                and g.class_name != "door"
            ):
                close_pairs += 1
        assert any(not o.detectable for o in w.objects)  # distractors exist
    assert kinds == set(CLASSES)
    assert close_pairs >= 3  # two bins side by side, a row of benches


def test_exact_occupancy_marks_walls_objects_and_free_corridor(worlds) -> None:  # type: ignore[no-untyped-def]
    w = worlds[1]
    occ = w.occupancy()
    yc = (w.corridor_y0 + w.corridor_y1) / 2
    col, row = occ.world_to_cell([[w.lobby_w + 2.0, yc], [w.lobby_w + 2.0, w.corridor_y0], [-0.7, -0.7]])
    assert occ.data[row[0], col[0]] == 0
    assert occ.data[row[1], col[1]] == 100
    assert occ.data[row[2], col[2]] == -1
    bench = next(g for g in w.ground_truth() if g.class_name == "bench")
    c, r = occ.world_to_cell([[bench.footprint.cx, bench.footprint.cy]])
    assert occ.data[r[0], c[0]] == 100


def test_depth_is_planar_and_ids_cover_their_objects(worlds) -> None:  # type: ignore[no-untyped-def]
    w = worlds[1]
    K = CameraIntrinsics.from_fov(320, 240, math.radians(60))
    yc = (w.corridor_y0 + w.corridor_y1) / 2
    cam_x = w.width - 1.2
    # Level camera looking at the east wall: every pixel on that plane has the same planar depth.
    T = T_from_xyyaw(cam_x, yc, 0.0) @ RobotConfig(pitch_rad=0.0).T_base_camera()
    view = Renderer(w).render(K, T)
    wall_depth = (w.width - 0.075) - (cam_x + 0.05)
    centre, corner = view.depth_m[120, 160], view.depth_m[100, 130]
    assert abs(centre - wall_depth) < 1e-3 and abs(corner - wall_depth) < 1e-3
    # Pixels labelled with an object back-project inside (or on) that object's footprint.
    T2 = T_from_xyyaw(w.lobby_w + 1.0, yc, 0.0) @ RobotConfig().T_base_camera()
    v2 = Renderer(w).render(K, T2)
    gt = {g.id: g for g in w.ground_truth()}
    checked = 0
    for oid in set(np.unique(v2.instance_ids).tolist()) & set(gt):
        vs, us = np.nonzero(v2.instance_ids == oid)
        pts = transform_points(T2, K.backproject(us, vs, v2.depth_m[vs, us]))
        fp = gt[oid].footprint
        grown = type(fp)(fp.cx, fp.cy, fp.length + 0.02, fp.width + 0.02, fp.yaw)
        assert grown.contains(pts[:, :2]).mean() > 0.99
        checked += 1
    assert checked >= 3
    assert v2.color.dtype == np.uint8 and v2.color.std() > 10


def test_patrol_walks_free_space_at_walking_speed_and_enters_open_rooms(worlds) -> None:  # type: ignore[no-untyped-def]
    w = worlds[2]
    cfg = RobotConfig()
    stamps, poses = patrol(w, cfg)
    speed = np.hypot(*np.diff(poses[:, :2], axis=0).T) / np.diff(stamps) * 1e9
    assert speed.max() <= cfg.speed_mps * 1.01 and speed.max() > 0.3
    occ = w.occupancy()
    col, row = occ.world_to_cell(poses[:, :2])
    assert (occ.data[row, col] == 0).all()
    for room in (r for r in w.rooms if r.door_open):
        assert np.hypot(poses[:, 0] - room.centre[0], poses[:, 1] - room.centre[1]).min() < 0.2
    far = np.flatnonzero(poses[:, 0] > w.width - 1.5)
    assert len(far) and far.max() < len(poses) - 10  # it turns at the end and comes back


def test_tf_chain_drifts_and_is_corrected(worlds) -> None:  # type: ignore[no-untyped-def]
    w = worlds[1]
    stamps, poses = patrol(w, RobotConfig())
    rng = np.random.default_rng(0)
    exact_map_odom, exact_odom = tf_chain(stamps, poses, None, rng)
    np.testing.assert_allclose(exact_map_odom[100] @ exact_odom[100], T_from_xyyaw(*poses[100]), atol=1e-12)
    T_mo, T_ob = tf_chain(stamps, poses, noise_preset("default").tf, rng)
    est = np.array([(a @ b)[:2, 3] for a, b in zip(T_mo, T_ob, strict=True)])
    err = np.hypot(*(est - poses[:, :2]).T)
    odom_err = np.hypot(*(np.array([b[:2, 3] for b in T_ob]) - poses[:, :2]).T)
    assert err.max() < 0.3 and np.median(err) < 0.05
    assert odom_err[-1] > err[-1]  # odometry alone drifts; SLAM corrections pull it back


def test_depth_noise_grows_with_distance_squared() -> None:
    rng = np.random.default_rng(0)
    near = corrupt_depth(np.full((200, 200), 1.0, np.float32), DepthNoise(0.0015, 0.0, 0.0), rng)
    far = corrupt_depth(np.full((200, 200), 3.0, np.float32), DepthNoise(0.0015, 0.0, 0.0), rng)
    assert abs(near.std() - 0.0015) < 0.0002 and abs(far.std() / near.std() - 9.0) < 0.6


def test_oracle_without_noise_returns_the_true_masks(worlds) -> None:  # type: ignore[no-untyped-def]
    w = worlds[1]
    run = make_run(w, RobotConfig(width=320, height=240), noise_preset("none"), 1)
    frame = next(f for f in run.frames(shade=False, max_frames=40) if f.index == 30)
    classes = {o.id: o.kind for o in w.objects if o.detectable}
    det = oracle_detect(frame.instance_ids, classes, noise_preset("none").detector, np.random.default_rng(0))
    assert len(det) >= 1
    for name, mask in zip(det.class_names, det.masks, strict=True):
        ids = np.unique(frame.instance_ids[mask])
        assert len(ids) == 1 and classes[int(ids[0])] == name


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(InputError, match="none, default, harsh"):
        noise_preset("loud")
    assert isinstance(noise_preset("harsh"), NoiseConfig)


def test_every_object_stands_inside_its_building() -> None:
    from engine.sim.world import generate_world

    for seed in range(1, 9):
        w = generate_world(seed)
        for o in w.objects:
            v = o.mesh.vertices
            # Lift doors sit in the west wall (x = 0 +- wall thickness); nothing may stand beyond a wall.
            assert v[:, 0].min() > -0.2 and v[:, 0].max() < w.width + 0.2, (seed, o.id, o.kind)
            assert v[:, 1].min() > -0.2 and v[:, 1].max() < w.height + 0.2, (seed, o.id, o.kind)


def _reference_render(r: Renderer, K: CameraIntrinsics, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The renderer's definition, pixel by pixel: one cast, Lambert shading of each hit's own normal turned toward
    the camera, texture noise per 4 cm cell."""
    xn, yn = K.ray_maps()
    d_cam = np.stack([xn.ravel(), yn.ravel(), np.ones(xn.size, np.float32)], axis=1)
    dirs = np.ascontiguousarray(d_cam @ T[:3, :3].astype(np.float32).T)
    origins = np.ascontiguousarray(np.broadcast_to(T[:3, 3].astype(np.float32), dirs.shape))
    hit = r._scene.run(origins, dirs, output=1)
    prim = hit["primID"]
    ok = prim >= 0
    depth = np.where(ok, hit["tfar"], 0.0).astype(np.float32)
    ids = np.zeros(len(prim), np.int32)
    ids[ok] = r.face_ids[prim[ok]]
    n = hit["Ng"][ok]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    n[np.einsum("ij,ij->i", n, dirs[ok]) > 0] *= -1
    diffuse = np.clip(n @ r.light, 0.0, 1.0) * 0.5 + np.abs(n[:, 2]) * 0.1 + 0.25
    p = origins[ok] + dirs[ok] * hit["tfar"][ok, None]
    cell = np.floor(p * 25.0).astype(np.int64)
    noise = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)) % 1000 / 1000.0
    color = np.zeros((len(prim), 3), np.float32)
    color[ok] = r.face_colors[prim[ok]] * ((r.ambient + diffuse) * (0.92 + 0.16 * noise)).astype(np.float32)[:, None]
    rgb = np.clip(color * 255.0, 0, 255).astype(np.uint8)
    return rgb.reshape(K.height, K.width, 3), depth.reshape(K.height, K.width), ids.reshape(K.height, K.width)


@pytest.mark.parametrize("seed", [1, 4])
def test_renderer_equals_its_per_pixel_definition(worlds, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Per-face shading and the two-thread cast change nothing: colour, depth and ids equal the per-pixel
    definition to the last bit, along the patrol (both sides of walls, objects near and far)."""
    w = worlds[seed]
    cfg = RobotConfig()
    K, Tb = cfg.intrinsics(), cfg.T_base_camera()
    _stamps, poses = patrol(w, cfg)
    r = Renderer(w)
    objects_seen = 0
    for k in np.linspace(0, len(poses) - 1, 6).astype(int):
        T = T_from_xyyaw(*poses[k]) @ Tb
        view = r.render(K, T)
        rgb, depth, ids = _reference_render(r, K, T)
        np.testing.assert_array_equal(view.depth_m, depth)
        np.testing.assert_array_equal(view.instance_ids, ids)
        np.testing.assert_array_equal(view.color, rgb)
        assert view.color.std() > 3  # shaded, not blank
        objects_seen += int((ids > 0).any())
    assert objects_seen >= 2
