"""The engine on real data: Redwood RGB-D frames and the source paper's saved map."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from engine.consistency import cloud_agreement
from engine.io import compare_with_paper, load_paper_markers, load_paper_rectangles, load_rgbd_folder, register_markers
from engine.transforms import transform_points


def test_consecutive_redwood_frames_agree_in_the_world(fixtures: Path) -> None:
    K, frames_iter = load_rgbd_folder(fixtures / "redwood-rgbd")
    frames = list(frames_iter)
    assert len(frames) == 5
    for a, b in itertools.pairwise(frames):
        pa = transform_points(a.T_world_camera, K.backproject_image(a.depth_m, 4))
        good = cloud_agreement(pa, K, b.depth_m, b.T_world_camera)
        assert good.overlap_fraction > 0.9
        assert good.median_m < 0.01  # "well under 5 cm": measured about 5 mm
        # The check can fail: a 5 cm error in B's pose shows up clearly in the tail.
        shifted = b.T_world_camera.copy()
        shifted[:3, 3] += [0.05, 0.0, 0.0]
        bad = cloud_agreement(pa, K, b.depth_m, shifted)
        assert bad.p90_m > 2 * good.p90_m


def test_paper_rectangles_are_read_as_six_landmarks(fixtures: Path) -> None:
    paper = load_paper_rectangles(fixtures / "paper-map1" / "semantic_rectangles.yaml")
    assert sorted(p.label for p in paper) == [
        "door", "door_1", "evacuation_box", "fire_extinguisher", "fire_hydrant", "rubbish_bin",
    ]  # fmt: skip
    door = next(p.landmark for p in paper if p.label == "door")
    assert door.class_name == "door"
    assert math.isclose(door.footprint.cx, 4.1347, abs_tol=1e-3) and math.isclose(
        door.footprint.length, 1.037, abs_tol=1e-3
    )


def test_raw_paper_points_register_into_the_papers_six_objects(fixtures: Path) -> None:
    points = load_paper_markers(fixtures / "paper-map1" / "semantic_markers.yaml")
    assert len(points) == 610
    assert sum(p.ns == "door_1" for p in points) == 54 and {p.class_name for p in points} >= {"door"}
    reg, stats = register_markers(points)
    ours = reg.landmarks()
    assert len(ours) == 6 and stats["observations"] > 50
    rows = compare_with_paper(ours, load_paper_rectangles(fixtures / "paper-map1" / "semantic_rectangles.yaml"))
    assert all("semmap_id" in r for r in rows)
    assert max(r["centre_distance_m"] for r in rows) < 0.15
    assert np.median([r["footprint_iou"] for r in rows]) > 0.5
