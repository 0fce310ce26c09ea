"""Helpers for scenario tests: a small camera and the box world of ``engine.synthetic``."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from engine import CameraIntrinsics, Detections, Observation, Registrar, RegistrarConfig, View, extract_observations
from engine.registration import LandmarkEvent
from engine.synthetic import Box, camera_pose, oracle_detections, render

K_SMALL = CameraIntrinsics.from_fov(320, 240, math.radians(60.0))
ONE_PLACE = RegistrarConfig(min_baseline_m=0.0)
"""For scenes watched from (nearly) one place, a fraction of a second long, that test something else: one
standpoint is enough (``RegistrarConfig.min_baseline_m`` has tests of its own)."""
WALL = Box((6.0, 0.0, 1.5), (0.1, 8.0, 3.0))


def bin_at(x: float, y: float, instance_id: int, yaw: float = 0.0) -> Box:
    return Box((x, y, 0.35), (0.4, 0.4, 0.7), yaw, "rubbish_bin", instance_id)


def view_frame(
    boxes: Sequence[Box], T_map_camera: np.ndarray, stamp_ns: int, K: CameraIntrinsics = K_SMALL
) -> tuple[list[Observation], View, Detections]:
    depth, ids = render(boxes, K, T_map_camera)
    det = oracle_detections(ids, boxes, min_pixels=30)
    obs, _ = extract_observations(det, depth, K, T_map_camera, stamp_ns)
    return obs, View(K, T_map_camera, depth), det


def drive(
    reg: Registrar,
    boxes: Sequence[Box],
    poses: Sequence[np.ndarray],
    start_ns: int = 0,
    detect: bool = True,
) -> list[LandmarkEvent]:
    """Step the registrar through ``poses`` at 10 Hz; returns every event."""
    events: list[LandmarkEvent] = []
    for k, T in enumerate(poses):
        stamp = start_ns + k * 100_000_000
        obs, view, _ = view_frame(boxes, T, stamp)
        events += reg.step(stamp, obs if detect else [], view)
    return events


def arc(n: int, x0: float = 0.0, y0: float = 0.0, dx: float = 0.08, dyaw: float = 0.02) -> list[np.ndarray]:
    return [camera_pose(x0 + dx * k, y0, dyaw * (k - n / 2)) for k in range(n)]
