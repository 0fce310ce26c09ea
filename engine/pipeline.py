"""One frame through the mapping core: detections + depth + pose -> observations -> registrar.

The service's workers, the offline replay and the evaluation all go through :func:`map_frame`, so a
stream mapped live and the same sequence mapped offline give the same landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.detections import Detections
from engine.observation import (
    Observation,
    ObservationConfig,
    Rejection,
    WeakDetection,
    extract_observations,
    weak_detections,
)
from engine.registration import LandmarkEvent, Registrar, View
from engine.transforms import F64


@dataclass(frozen=True)
class FrameResult:
    observations: list[Observation]
    rejections: list[Rejection]
    events: list[LandmarkEvent]


def map_frame(
    registrar: Registrar,
    detections: Detections,
    depth_m: NDArray[np.float32],
    intrinsics: CameraIntrinsics,
    T_map_camera: F64,
    stamp_ns: int,
    config: ObservationConfig = ObservationConfig(),
    weak: Detections | None = None,
    source: str = "",
) -> FrameResult:
    """Extract the frame's observations and register them (with negative evidence from the depth).
    ``weak``: the detector's detections below their class's threshold (``OnnxDetector.detect_split``): a
    confirmed landmark of its class within the class's gate of one is not counted as missed in this frame.
    ``source``: the robot (camera) that took the frame, when several map one registrar (``Registrar.step``)."""
    obs, rejections = extract_observations(detections, depth_m, intrinsics, T_map_camera, stamp_ns, config)
    faint: list[WeakDetection] = []
    if weak is not None and len(weak):
        faint = weak_detections(weak, depth_m, intrinsics, T_map_camera, stamp_ns, config)
    events = registrar.step(stamp_ns, obs, View(intrinsics, T_map_camera, depth_m), faint, source)
    return FrameResult(obs, rejections, events)
