"""``semmap bench engine``: observation extraction + registration per frame, detector excluded.

Frames are 640x480 renders of a corridor with 10 detectable objects (exact depth and masks from
:mod:`engine.synthetic`), pre-rendered so only the engine is timed. The baseline, timed on the same
frames in the same run, is one full-frame back-projection of the depth image into the map frame:
the smallest job any RGB-D mapper does per frame, so ``ratio_to_baseline`` is comparable across
machines where absolute milliseconds are not.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from engine.camera import CameraIntrinsics
from engine.classes import CLASSES
from engine.detections import Detections
from engine.observation import extract_observations, weak_detections
from engine.occupancy import OccupancyMap
from engine.registration import Registrar, View
from engine.registration.doorways import Doorways
from engine.synthetic import Box, camera_pose, oracle_detections, render
from engine.transforms import F64, transform_points

_OBJECTS: list[tuple[str, tuple[float, float, float], tuple[float, float, float]]] = [
    # class, centre (x, y, z), size (lx, ly, lz): along a corridor's left (+y) and right (-y) walls
    ("door", (4.0, 1.45, 1.0), (0.9, 0.06, 2.0)),
    ("rubbish_bin", (3.0, -1.25, 0.35), (0.4, 0.4, 0.7)),
    ("rubbish_bin", (3.5, -1.25, 0.35), (0.4, 0.4, 0.7)),
    ("bench", (5.2, -1.2, 0.23), (1.6, 0.45, 0.46)),
    ("fire_extinguisher", (2.6, 1.38, 0.65), (0.18, 0.18, 0.55)),
    ("fire_hydrant", (5.6, 1.35, 1.1), (0.7, 0.2, 0.8)),
    ("evacuation_box", (3.3, 1.38, 1.3), (0.5, 0.15, 0.4)),
    ("door", (6.8, -1.47, 1.0), (0.9, 0.06, 2.0)),
    ("rubbish_bin", (6.2, 1.2, 0.3), (0.35, 0.35, 0.6)),
    ("fire_extinguisher", (4.8, -1.38, 0.5), (0.16, 0.16, 0.5)),
]


def bench_scene() -> list[Box]:
    """The benchmark corridor: walls at y = +-1.5 m, an end wall, and the 10 objects."""
    boxes = [
        Box((5.0, 1.55, 1.5), (14.0, 0.1, 3.0)),
        Box((5.0, -1.55, 1.5), (14.0, 0.1, 3.0)),
        Box((10.0, 0.0, 1.5), (0.1, 3.2, 3.0)),
    ]
    boxes += [Box(c, s, 0.0, name, i + 1) for i, (name, c, s) in enumerate(_OBJECTS)]
    return boxes


def bench_grid(resolution: float = 0.05) -> OccupancyMap:
    """The corridor's occupancy map as a prior SLAM map would show it, its doors open at mapping time: every box
    but the doors occupied (all stand in the 0.1-1.8 m band), and a door-wide gap cut through the wall behind each
    door."""
    x0, y0, x1, y1 = -2.0, -2.5, 11.0, 2.5
    cols, rows = round((x1 - x0) / resolution), round((y1 - y0) / resolution)
    data = np.zeros((rows, cols), np.int8)

    def cells(b: Box) -> tuple[slice, slice]:
        (cx, cy, _), (lx, ly, _) = b.centre, b.size
        c0, c1 = round((cx - lx / 2 - x0) / resolution), round((cx + lx / 2 - x0) / resolution)
        r0, r1 = round((cy - ly / 2 - y0) / resolution), round((cy + ly / 2 - y0) / resolution)
        return slice(max(r0, 0), max(r1, r0 + 1)), slice(max(c0, 0), max(c1, c0 + 1))

    boxes = bench_scene()
    for b in boxes:  # all axis-aligned
        if b.class_name != "door":
            data[cells(b)] = 100
    for b in boxes:
        if b.class_name == "door":
            (cx, cy, cz), (lx, _ly, lz) = b.centre, b.size
            data[cells(Box((cx, cy, cz), (lx, 1.0, lz)))] = 0  # the doorway, through the wall
    return OccupancyMap(data, resolution, (x0, y0, 0.0))


@dataclass(frozen=True)
class BenchFrame:
    stamp_ns: int
    T_map_camera: F64
    depth_m: np.ndarray[Any, np.dtype[np.float32]]
    detections: Detections


def make_frames(
    n_frames: int, progress: Callable[[int, int], None] | None = None
) -> tuple[CameraIntrinsics, list[BenchFrame]]:
    """Render ``n_frames`` views walking slowly down the corridor at 30 Hz."""
    K = CameraIntrinsics.from_fov(640, 480, math.radians(60.0))
    boxes = bench_scene()
    frames = []
    for k in range(n_frames):
        x = -0.8 + 0.01 * k
        yaw = 0.04 * math.sin(k / 7.0)
        T = camera_pose(x, 0.0, yaw, height=1.2, pitch=0.12)
        depth, ids = render(boxes, K, T)
        frames.append(BenchFrame(k * 33_333_333, T, depth, oracle_detections(ids, boxes)))
        if progress:
            progress(k + 1, n_frames)
    return K, frames


WEAK_PER_FRAME = 25


def clutter(det: Detections, n: int, rng: np.random.Generator) -> Detections:
    """``n`` weak detections for a frame like ``det``'s: rectangles of 20-160 px anywhere in the image, of random
    classes and scores below any threshold (what a detector reports in real clutter)."""
    H, W = det.masks.shape[1:] if len(det) else (480, 640)
    masks = np.zeros((n, H, W), bool)
    boxes = np.zeros((n, 4), np.float32)
    for i in range(n):
        w, h = rng.integers(20, 160, 2)
        x, y = int(rng.integers(0, W - w)), int(rng.integers(0, H - h))
        masks[i, y:y + h, x:x + w] = True
        boxes[i] = (x, y, x + w, y + h)
    names = tuple(CLASSES[int(k)] for k in rng.integers(0, len(CLASSES), n))
    return Detections(names, rng.uniform(0.1, 0.3, n).astype(np.float32), boxes, masks)


def _weak_bench(K: CameraIntrinsics, frames: list[BenchFrame], rounds: int) -> dict[str, float]:
    """Per-frame cost of ``WEAK_PER_FRAME`` weak detections: extracted first (every one an observation), or as
    :class:`WeakDetection` extracted only near a track; both against registering the frame without them."""
    rng = np.random.default_rng(0)
    weak = [clutter(f.detections, WEAK_PER_FRAME, rng) for f in frames]
    eager_ms, lazy_ms = [], []
    for _ in range(rounds):
        plain, eager, lazy = Registrar(), Registrar(), Registrar()
        for f, w in zip(frames, weak, strict=True):
            obs, _rej = extract_observations(f.detections, f.depth_m, K, f.T_map_camera, f.stamp_ns)
            view = View(K, f.T_map_camera, f.depth_m)
            t0 = time.perf_counter()
            plain.step(f.stamp_ns, obs, view)
            t1 = time.perf_counter()
            eager.step(f.stamp_ns, obs, view, extract_observations(w, f.depth_m, K, f.T_map_camera, f.stamp_ns)[0])
            t2 = time.perf_counter()
            lazy.step(f.stamp_ns, obs, view, weak_detections(w, f.depth_m, K, f.T_map_camera, f.stamp_ns))
            t3 = time.perf_counter()
            eager_ms.append((t2 - t1 - (t1 - t0)) * 1e3)
            lazy_ms.append((t3 - t2 - (t1 - t0)) * 1e3)
    return {"weak_per_frame": WEAK_PER_FRAME, "weak_extract_all_median_ms": statistics.median(eager_ms),
            "weak_median_ms": statistics.median(lazy_ms), "weak_target_ms": 2.0}  # fmt: skip


def _pctl(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_engine_bench(
    n_frames: int = 30, rounds: int = 10, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Time extraction + registration over ``rounds`` passes of ``n_frames`` frames; returns the JSON."""
    cv2.setNumThreads(1)
    pinned = None
    if hasattr(os, "sched_setaffinity"):
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        pinned = cpu
    K, frames = make_frames(n_frames, progress)
    instances = [len(f.detections) for f in frames]
    per_frame, extract_ms, register_ms, baseline_ms, doorways_ms = [], [], [], [], []
    landmarks = 0
    grid = bench_grid()
    placed: list[tuple[float, float]] = []
    for _ in range(rounds):
        reg = Registrar()
        # the same frames again with the corridor's map: doors placed at its doorways (as the service does)
        reg_d = Registrar(None, Doorways(grid))
        for f in frames:
            t0 = time.perf_counter()
            transform_points(f.T_map_camera, K.backproject_image(f.depth_m))
            t1 = time.perf_counter()
            obs, _rej = extract_observations(f.detections, f.depth_m, K, f.T_map_camera, f.stamp_ns)
            t2 = time.perf_counter()
            reg.step(f.stamp_ns, obs, View(K, f.T_map_camera, f.depth_m))
            t3 = time.perf_counter()
            reg_d.step(f.stamp_ns, obs, View(K, f.T_map_camera, f.depth_m))
            doorways_ms.append((time.perf_counter() - t3) * 1e3)
            baseline_ms.append((t1 - t0) * 1e3)
            extract_ms.append((t2 - t1) * 1e3)
            register_ms.append((t3 - t2) * 1e3)
            per_frame.append((t3 - t1) * 1e3)
        landmarks = len(reg.landmarks())
        placed = [
            (round(lm.footprint.cx, 2), round(lm.footprint.cy, 2))
            for lm in reg_d.landmarks()
            if lm.class_name == "door"
        ]
    median = statistics.median(per_frame)
    base = statistics.median(baseline_ms)
    weak = _weak_bench(K, frames, max(1, rounds // 2))
    return {
        "bench": "engine",
        "frames_per_s": 1e3 / median,
        "median_ms": median,
        "p95_ms": _pctl(per_frame, 95),
        "extract_median_ms": statistics.median(extract_ms),
        "register_median_ms": statistics.median(register_ms),
        "register_with_doorways_median_ms": statistics.median(doorways_ms),
        "register_with_doorways_p95_ms": _pctl(doorways_ms, 95),
        "register_p95_ms": _pctl(register_ms, 95),
        "doors_placed_at": placed,
        "baseline": "full-frame back-projection of the 640x480 depth image into the map frame",
        "baseline_median_ms": base,
        "ratio_to_baseline": median / base,
        "target_frames_per_s": 200.0,
        "meets_target": 1e3 / median >= 200.0,
        "frames_timed": len(per_frame),
        **weak,
        "instances_per_frame_median": statistics.median(instances),
        "landmarks": landmarks,
        "image": [K.width, K.height],
        "cpu_pinned": pinned,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
    }
