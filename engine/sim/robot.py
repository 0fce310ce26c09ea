"""The simulated robot: a patrol on the free space, its camera, and the TF chain it would publish.

The patrol loops the lobby, drives the corridor east, enters every room whose door is open (turns in
place there, 360 degrees), turns at the corridor's end and drives back (revisits), at a walking
speed. Poses are sampled at the TF rate; frames are every ``tf_per_frame``-th sample.
TF: ``map -> odom`` (SLAM corrections: piecewise constant, jumps), ``odom -> base_link`` (odometry
with drift), ``base_link -> camera_optical`` (static mast).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.sim.world import WALL_T, World
from engine.transforms import F64, T_LINK_OPTICAL, compose, invert_transform, transform_from_xyz_rpy

NS = 1_000_000_000


@dataclass(frozen=True)
class RobotConfig:
    speed_mps: float = 0.8
    turn_rate_rps: float = 1.0
    tf_hz: float = 50.0
    tf_per_frame: int = 5
    """Frames at tf_hz / tf_per_frame (default 10 Hz)."""
    mast_height_m: float = 1.1
    pitch_rad: float = 0.15
    pause_s: float = 1.0
    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0

    def intrinsics(self) -> CameraIntrinsics:
        """An Orbbec Astra-like camera: 640x480, about 60 degrees horizontal field of view."""
        return CameraIntrinsics.from_fov(self.width, self.height, math.radians(self.hfov_deg))

    def T_base_camera(self) -> F64:
        out: F64 = transform_from_xyz_rpy(0.05, 0.0, self.mast_height_m, 0.0, self.pitch_rad, 0.0) @ T_LINK_OPTICAL
        return out


def _route(world: World) -> list[tuple[str, float, float]]:
    """Waypoints ("go", x, y) and actions ("spin", angle, 0) / ("pause", seconds, 0)."""
    inset = 2.0
    lw, H = world.lobby_w, world.height
    yc = (world.corridor_y0 + world.corridor_y1) / 2 - 0.1
    route: list[tuple[str, float, float]] = [("go", inset, inset)]
    route += [("go", lw - inset, inset), ("go", lw - inset, H - inset), ("go", inset, H - inset), ("go", inset, inset)]
    route += [("pause", 1.0, 0.0), ("go", lw - 0.5, yc)]
    for room in sorted((r for r in world.rooms if r.door_open), key=lambda r: r.door_x):
        line = world.corridor_y1 if room.north else world.corridor_y0
        inside = line + (1.0 if room.north else -1.0) * (WALL_T / 2 + 0.8)
        cx, cy = room.centre
        route += [("go", room.door_x, yc), ("go", room.door_x, inside), ("go", cx, cy), ("spin", 2 * math.pi, 0.0)]
        route += [("go", room.door_x, inside), ("go", room.door_x, yc)]
    route += [("go", world.width - 1.0, yc), ("pause", 1.0, 0.0), ("go", lw - 0.5, yc), ("go", lw / 2, H / 2)]
    return route


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def patrol(world: World, cfg: RobotConfig = RobotConfig()) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """True robot poses along the patrol: stamps (N,) int ns and ``(x, y, yaw)`` (N, 3), at cfg.tf_hz."""
    dt = 1.0 / cfg.tf_hz
    route = _route(world)
    x, y = route[0][1], route[0][2]
    yaw = 0.0
    out: list[tuple[float, float, float]] = [(x, y, yaw)]

    def turn_to(target: float) -> None:
        nonlocal yaw
        while True:
            err = _wrap(target - yaw)
            step = cfg.turn_rate_rps * dt
            if abs(err) <= step:
                yaw = target
                out.append((x, y, yaw))
                return
            yaw = _wrap(yaw + math.copysign(step, err))
            out.append((x, y, yaw))

    for action, a, b in route[1:]:
        if action == "go":
            dist = math.hypot(a - x, b - y)
            if dist < 1e-6:
                continue
            turn_to(math.atan2(b - y, a - x))
            n = max(1, math.ceil(dist / (cfg.speed_mps * dt)))
            x0, y0 = x, y
            for k in range(1, n + 1):
                x, y = x0 + (a - x0) * k / n, y0 + (b - y0) * k / n
                out.append((x, y, yaw))
        elif action == "spin":
            n = math.ceil(a / (cfg.turn_rate_rps * dt))
            for _ in range(n):
                yaw = _wrap(yaw + a / n)
                out.append((x, y, yaw))
        else:
            out += [(x, y, yaw)] * math.ceil(a / dt)
    poses = np.asarray(out)
    stamps = (np.arange(len(poses)) * (NS / cfg.tf_hz)).astype(np.int64)
    return stamps, poses


def T_from_xyyaw(x: float, y: float, yaw: float) -> F64:
    return transform_from_xyz_rpy(x, y, 0.0, 0.0, 0.0, yaw)


@dataclass(frozen=True)
class TFNoise:
    odom_trans_rel: float = 0.02
    """Odometry scale error per metre driven (1 sigma)."""
    odom_rot_rel: float = 0.01
    """Heading error per radian turned, plus a little per metre (1 sigma)."""
    slam_period_s: float = 2.0
    slam_sigma_m: float = 0.02
    slam_sigma_rad: float = 0.004
    stamp_jitter_s: float = 0.004
    """Image stamps are off from the true capture time by this (1 sigma)."""


def tf_chain(
    stamps: NDArray[np.int64], poses: NDArray[np.float64], noise: TFNoise | None, rng: np.random.Generator
) -> tuple[list[F64], list[F64]]:
    """``T_map_odom`` and ``T_odom_base`` per sample: drifting odometry, SLAM corrections with jumps."""
    T_true = [T_from_xyyaw(*p) for p in poses]
    if noise is None:
        return [np.eye(4) for _ in T_true], T_true
    T_odom = [T_true[0]]
    for k in range(1, len(T_true)):
        d = invert_transform(T_true[k - 1]) @ T_true[k]
        dx, dy = d[0, 3], d[1, 3]
        dth = math.atan2(d[1, 0], d[0, 0])
        dist = math.hypot(dx, dy)
        s = 1.0 + rng.normal(0, noise.odom_trans_rel)
        dth_n = dth + rng.normal(0, noise.odom_rot_rel * abs(dth) + 0.002 * dist + 1e-9)
        T_odom.append(T_odom[-1] @ T_from_xyyaw(dx * s, dy * s, dth_n))
    period = round(noise.slam_period_s * NS)
    T_map_odom: list[F64] = []
    current = np.eye(4)
    next_fix = 0
    for k, t in enumerate(stamps):
        if t >= next_fix:
            err = T_from_xyyaw(
                rng.normal(0, noise.slam_sigma_m),
                rng.normal(0, noise.slam_sigma_m),
                rng.normal(0, noise.slam_sigma_rad),
            )
            current = compose(T_true[k], err, invert_transform(T_odom[k]))
            next_fix = int(t) + period
        T_map_odom.append(current)
    return T_map_odom, T_odom
