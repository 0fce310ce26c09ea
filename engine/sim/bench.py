"""``semmap bench sim``: the simulator's frame rate at 640x480 with shading, on one building's patrol.

Times :meth:`Renderer.render` alone and a simulated robot's whole frame (render, depth noise, 16UC1 encoding,
TF) over the same poses. The baseline, timed on the same machine in the same run, is the engine bench's: one
full-frame back-projection of a 640x480 depth image into the map frame, so ``ratio_to_baseline`` compares across
machines where milliseconds do not.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Any

import numpy as np

from engine.sim.noise import noise_preset
from engine.sim.render import Renderer
from engine.sim.robot import RobotConfig, T_from_xyyaw
from engine.sim.run import make_run
from engine.sim.world import generate_world
from engine.transforms import transform_points

TARGET_FRAMES_PER_S = 20.0


def run_sim_bench(frames: int = 60, seed: int = 1) -> dict[str, Any]:
    """Render ``frames`` views spread along building ``seed``'s patrol; returns the JSON."""
    world = generate_world(seed)
    robot = RobotConfig()
    run = make_run(world, robot, noise_preset("default"), seed)
    K, Tb = run.intrinsics, run.T_base_camera
    renderer = Renderer(world)
    picks = np.linspace(0, len(run.poses) - 1, frames).astype(int)
    poses = [T_from_xyyaw(*(float(v) for v in run.poses[k])) @ Tb for k in picks]
    renderer.render(K, poses[0])  # warm: ray table, thread pool
    render_ms, baseline_ms = [], []
    for T in poses:
        t0 = time.perf_counter()
        view = renderer.render(K, T)
        t1 = time.perf_counter()
        transform_points(T, K.backproject_image(view.depth_m))
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        baseline_ms.append((t2 - t1) * 1e3)
    frame_ms = []
    it = run.frames(max_frames=frames + 1)
    next(it)
    t0 = time.perf_counter()
    for _f in it:
        t1 = time.perf_counter()
        frame_ms.append((t1 - t0) * 1e3)
        t0 = t1
    render_med, frame_med, base = (statistics.median(v) for v in (render_ms, frame_ms, baseline_ms))
    return {
        "bench": "sim",
        "building": seed,
        "image": [K.width, K.height],
        "render_median_ms": render_med,
        "render_frames_per_s": 1e3 / render_med,
        "robot_frame_median_ms": frame_med,
        "robot_frames_per_s": 1e3 / frame_med,
        "baseline": "full-frame back-projection of the 640x480 depth image into the map frame",
        "baseline_median_ms": base,
        "ratio_to_baseline": frame_med / base,
        "target_frames_per_s": TARGET_FRAMES_PER_S,
        "meets_target": 1e3 / frame_med >= TARGET_FRAMES_PER_S,
        "frames_timed": len(frame_ms),
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
    }
