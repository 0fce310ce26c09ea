from __future__ import annotations

import math

import numpy as np
import pytest

from engine import (
    Detections,
    Footprint,
    InputError,
    ObservationConfig,
    ObservationRejected,
    RejectReason,
    TransformError,
    extract_observations,
    observe_instance,
)
from engine.synthetic import Box, camera_pose, oracle_detections, render
from tests.engine.scene import K_SMALL, WALL

T0 = camera_pose(0.0, 0.0, 0.0)


def _one(world: list[Box], T: np.ndarray = T0, cfg: ObservationConfig = ObservationConfig()):  # type: ignore[no-untyped-def]
    depth, ids = render(world, K_SMALL, T)
    det = oracle_detections(ids, world)
    obs, rej = extract_observations(det, depth, K_SMALL, T, 0, cfg)
    return obs, rej, depth, ids


def test_box_geometry_is_recovered_without_the_wall_behind() -> None:
    # A rotated bench seen from above-front: its points must not reach the wall at x = 6.
    bench = Box((3.0, 0.0, 0.25), (1.6, 0.5, 0.5), 0.4, "bench", 1)
    obs, rej, _, _ = _one([WALL, bench])
    assert rej == [] and len(obs) == 1
    o = obs[0]
    assert o.points_map[:, 0].max() < 3.0 + 0.9  # no wall points (wall is at x = 5.95)
    assert abs(o.z_max - 0.5) < 0.03 and o.z_min > -0.01
    assert abs(o.footprint.yaw - 0.4) < 0.1  # the top face shows the full rectangle
    # Mask erosion and voxel means pull the edges in by a few centimetres each.
    assert abs(o.footprint.length - 1.6) < 0.2 and abs(o.footprint.width - 0.5) < 0.08
    assert o.footprint.iou(Footprint(3.0, 0.0, 1.6, 0.5, 0.4)) > 0.75
    # the top face is seen at a grazing angle: its eroded far edge costs most (about 8 cm here)
    assert math.dist((o.footprint.cx, o.footprint.cy), (3.0, 0.0)) < 0.1
    assert len(o.points_map) <= ObservationConfig().max_points
    assert 2.0 < o.distance_m < 4.0 and 0.0 <= o.view_angle_rad < 0.6 and 0 < o.weight <= 1


def test_mask_bleeding_onto_the_background_is_cleaned() -> None:
    ext = Box((3.0, 0.0, 0.6), (0.2, 0.2, 0.5), 0.0, "fire_extinguisher", 1)
    depth, ids = render([WALL, ext], K_SMALL, T0)
    mask = ids == 1
    import cv2

    fat = cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)  # 4 px of wall around it
    o = observe_instance(fat, None, "fire_extinguisher", 0.9, depth, K_SMALL, T0, 0)
    assert o.points_map[:, 0].max() < 3.2  # the wall at 5.95 m was rejected as another depth cluster
    assert abs(o.z_max - 0.85) < 0.04


def test_foreground_occluder_inside_the_mask_is_rejected() -> None:
    # A thin pole in front of a door, the detector's door mask covers the pole too.
    door = Box((4.0, 0.0, 1.0), (0.06, 0.9, 2.0), 0.0, "door", 1)
    pole = Box((2.0, 0.0, 1.0), (0.1, 0.1, 2.0))
    depth, _ = render([WALL, door, pole], K_SMALL, T0)
    _, ids_clear = render([WALL, door], K_SMALL, T0)
    mask = ids_clear == 1
    o = observe_instance(mask, None, "door", 0.9, depth, K_SMALL, T0, 0)
    assert o.points_map[:, 0].min() > 3.9  # none of the pole's points at x = 2


def test_flying_pixels_at_depth_edges_are_dropped() -> None:
    ext = Box((3.0, 0.0, 0.6), (0.2, 0.2, 0.5), 0.0, "fire_extinguisher", 1)
    depth, ids = render([WALL, ext], K_SMALL, T0)
    mask = ids == 1
    edge = mask & ~np.roll(mask, 1, axis=1)
    depth[edge] = 4.5  # mixed pixels halfway to the wall, a classic ToF/structured-light artefact
    cfg = ObservationConfig(erode_px=0, cluster_gap_abs_m=10.0)  # only the flying-pixel filter can help
    o = observe_instance(mask, None, "fire_extinguisher", 0.9, depth, K_SMALL, T0, 0, cfg)
    assert o.points_map[:, 0].max() < 3.2


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda m, d: (np.zeros_like(m), d), RejectReason.EMPTY_MASK),
        (lambda m, d: (m, np.zeros_like(d)), RejectReason.NO_VALID_DEPTH),
        (lambda m, d: (m & (np.cumsum(m.ravel()).reshape(m.shape) <= 10), d), RejectReason.TOO_FEW_POINTS),
    ],
)
def test_degenerate_instances_are_rejected_with_a_reason(mutate, reason: RejectReason) -> None:  # type: ignore[no-untyped-def]
    ext = Box((3.0, 0.0, 0.6), (0.2, 0.2, 0.5), 0.0, "fire_extinguisher", 1)
    depth, ids = render([WALL, ext], K_SMALL, T0)
    mask, depth = mutate(ids == 1, depth)
    with pytest.raises(ObservationRejected) as info:
        observe_instance(mask, None, "fire_extinguisher", 0.9, depth, K_SMALL, T0, 0)
    assert info.value.reason is reason


def test_zero_extent_is_degenerate() -> None:
    depth = np.zeros((240, 320), np.float32)
    mask = np.zeros((240, 320), bool)
    mask[100:140, 160] = True  # one column of pixels at one depth: a vertical line, no x-y extent
    depth[100:140, 160] = 3.0
    cfg = ObservationConfig(erode_px=0)
    level = camera_pose(0.0, 0.0, 0.0, pitch=0.0)  # the pixel column maps to a vertical line in the map
    with pytest.raises(ObservationRejected) as info:
        observe_instance(mask, None, "door", 0.9, depth, K_SMALL, level, 0, cfg)
    assert info.value.reason is RejectReason.DEGENERATE_EXTENT


def test_rejections_are_counted_not_raised_per_frame() -> None:
    ext = Box((3.0, 0.0, 0.6), (0.2, 0.2, 0.5), 0.0, "fire_extinguisher", 1)
    depth, ids = render([WALL, ext], K_SMALL, T0)
    masks = np.stack([ids == 1, np.zeros_like(ids, bool)])
    det = Detections.from_masks(["fire_extinguisher", "door"], [0.9, 0.8], masks)
    obs, rej = extract_observations(det, depth, K_SMALL, T0, 0)
    assert len(obs) == 1 and [(r.detection_index, r.reason) for r in rej] == [(1, RejectReason.EMPTY_MASK)]


def test_bad_frames_get_specific_errors() -> None:
    depth = np.ones((240, 320), np.float32)
    det = Detections.empty(240, 320)
    with pytest.raises(InputError, match="camera is 320x240"):
        extract_observations(det, np.ones((10, 10), np.float32), K_SMALL, T0, 0)
    with pytest.raises(InputError, match="float32"):
        extract_observations(det, depth.astype(np.uint16), K_SMALL, T0, 0)
    bad = T0.copy()
    bad[0, 3] = np.nan
    with pytest.raises(TransformError, match="NaN"):
        extract_observations(det, depth, K_SMALL, bad, 0)
    with pytest.raises(TransformError, match="orthonormal"):
        extract_observations(det, depth, K_SMALL, np.diag([1.0, 2.0, 1.0, 1.0]), 0)
    with pytest.raises(InputError, match="masks"):
        extract_observations(
            Detections.from_masks(["door"], [0.5], np.ones((1, 100, 100), bool)), depth, K_SMALL, T0, 0
        )
    with pytest.raises(InputError, match="unknown classes"):
        Detections.from_masks(["sofa"], [0.5], np.ones((1, 240, 320), bool))
    with pytest.raises(InputError, match="scores"):
        Detections.from_masks(["door"], [1.5], np.ones((1, 240, 320), bool))
