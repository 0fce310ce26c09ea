"""Instance labels from the map: quality against the simulator's instance ids, and the dataset written."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from engine.autolabel import LabelBox, LabelConfig, PosedFrame, label_box, label_frame, write_dataset
from engine.detect.dataset import validate_dataset
from engine.footprint import Footprint
from engine.synthetic import Box, camera_pose, render
from tests.engine.scene import K_SMALL, WALL, bin_at


def _label_box(b: Box) -> LabelBox:
    (x, y, z), (lx, ly, lz) = b.centre, b.size
    return LabelBox(b.instance_id, b.class_name, Footprint(x, y, lx, ly, b.yaw), z - lz / 2, z + lz / 2)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1))


def test_a_box_in_plain_view_is_its_object() -> None:
    world = [WALL, bin_at(3.0, -0.4, 1, yaw=0.3), bin_at(3.0, 0.6, 2)]
    T = camera_pose(0.5, 0.0, 0.0)
    depth, ids = render(world, K_SMALL, T)
    labels = {lb.landmark_id: lb for lb in label_frame([_label_box(b) for b in world[1:]], K_SMALL, T, depth)}
    for i in (1, 2):
        assert not labels[i].skipped and _iou(labels[i].mask, ids == i) > 0.9, labels[i]
        assert labels[i].visibility == pytest.approx(1.0) and labels[i].truncation == 0.0


def test_occluded_truncated_and_absent_boxes_are_not_labels() -> None:
    front, behind = bin_at(2.0, 0.0, 1), bin_at(3.5, 0.0, 2)  # one hides the other
    T = camera_pose(0.0, 0.0, 0.0)
    depth, _ = render([WALL, front, behind], K_SMALL, T)
    assert label_box(_label_box(behind), K_SMALL, T, depth).skipped == "occluded"
    edge = bin_at(2.0, 1.35, 3)  # mostly out of the image on the left
    depth, _ = render([WALL, edge], K_SMALL, T)
    assert label_box(_label_box(edge), K_SMALL, T, depth).skipped == "truncated"
    # A 3.6 m bench whose larger part runs far out of the image on the right: truncated, however long it is.
    for y, skipped in ((0.0, ""), (-2.0, "truncated")):
        long = Box((3.0, y, 0.25), (0.4, 3.6, 0.5), 0.0, "bench", 6)
        depth, _ = render([WALL, long], K_SMALL, T)
        assert label_box(_label_box(long), K_SMALL, T, depth).skipped == skipped
    # A landmark where nothing stands: the camera sees the wall behind, through the box: no label on nothing.
    depth, _ = render([WALL], K_SMALL, T)
    ghost = label_box(_label_box(bin_at(3.0, 0.0, 4)), K_SMALL, T, depth)
    assert ghost.pixels == 0 and ghost.skipped == "tiny"
    # Behind the camera: not in view at all.
    assert label_box(_label_box(bin_at(-2.0, 0.0, 5)), K_SMALL, T, depth) is None


def test_write_dataset_is_a_valid_yolo_seg_folder(tmp_path: Path) -> None:
    world = [WALL, bin_at(3.0, -0.5, 1), Box((3.2, 0.7, 0.25), (1.2, 0.4, 0.5), 0.0, "bench", 2)]
    frames = []
    for k in range(10):
        T = camera_pose(0.1 * k, 0.0, 0.02 * (k - 5))
        depth, ids = render(world, K_SMALL, T)
        color = np.full((*depth.shape, 3), 90, np.uint8)
        color[ids == 1] = (200, 40, 40)
        frames.append(PosedFrame(k, k * 100_000_000, color, depth, T, K_SMALL))
    boxes = [_label_box(b) for b in world[1:]]
    manifest = write_dataset(iter(frames), len(frames), boxes, tmp_path / "ds", every=2, val_fraction=0.2)
    assert manifest["images"] == {"train": 4, "val": 1}  # frames 0, 2, 4, 6 and, from the route's end, 8
    assert manifest["instances"]["rubbish_bin"] == 5 and manifest["instances"]["bench"] == 5
    report = validate_dataset(tmp_path / "ds")
    assert report.ok, report
    # The polygon written for frame 4's bin fills back to its mask.
    line = next(
        x
        for x in (tmp_path / "ds/labels/train/f000004.txt").read_text().splitlines()
        if x.startswith("1 ")  # class 1: rubbish_bin
    )
    H, W = frames[4].depth_m.shape
    poly = (np.array(line.split()[1:], float).reshape(-1, 2) * [W, H]).round().astype(np.int32)
    filled = np.zeros((H, W), np.uint8)
    cv2.fillPoly(filled, [poly], 1)
    _, ids = render(world, K_SMALL, frames[4].T_map_camera)
    assert _iou(filled.astype(bool), ids == 1) > 0.85
    saved = json.loads((tmp_path / "ds/manifest.json").read_text())
    assert saved["frames"][0]["instances"][0]["landmark_id"] in (1, 2)
    assert (tmp_path / "ds/contact_sheet.jpg").stat().st_size > 1000
    with pytest.raises(Exception, match="already holds a dataset"):
        write_dataset(iter(frames), len(frames), boxes, tmp_path / "ds")
    with pytest.raises(Exception, match="no landmarks"):
        write_dataset(iter(frames), len(frames), [], tmp_path / "other")


@pytest.mark.slow
def test_labels_from_ground_truth_boxes_match_the_simulators_instances() -> None:
    """A simulated patrol (building 2, 640x480, default noise, every 5th of its first 900 frames), the camera pose
    from the recorded TF (not the true pose). Measured: median mask IoU 0.827, precision 0.973 (a label's pixels
    mostly on its object; the misses are doorway reveals inside door boxes), recall 0.896 of the visible instances
    (at least 150 pixels, half of the box unoccluded and in the image as the true pose shows it) matched at IoU
    0.5. The bounds leave room for rendering differences between machines, not for a worse labeller."""
    from engine.sim.noise import noise_preset
    from engine.sim.robot import RobotConfig
    from engine.sim.run import make_run
    from engine.sim.world import generate_world
    from engine.tf import TransformBuffer

    world = generate_world(2)
    run = make_run(world, RobotConfig(width=640, height=480), noise_preset("default"), 2)
    boxes = []
    for o in world.objects:
        if o.detectable:
            g = o.ground_truth()
            boxes.append(LabelBox(o.id, g.class_name, g.footprint, g.z_min, g.z_max))
    cfg = LabelConfig()
    tf = TransformBuffer(cache_ns=30_000_000_000)
    tf.add("base_link", "camera", 0, run.T_base_camera, static=True)
    ious, on_object, visible, found = [], [], 0, 0
    for k, f in enumerate(run.frames(shade=False, max_frames=900)):
        for e in f.tf:
            tf.add(e.parent, e.child, e.stamp_ns, e.T)
        if k % 5:
            continue
        T = tf.lookup("map", "camera", f.stamp_ns)
        got = {lb.landmark_id: lb for lb in label_frame(boxes, run.intrinsics, T, f.depth_m, cfg) if not lb.skipped}
        for i, lb in got.items():
            true = f.instance_ids == i
            ious.append(_iou(lb.mask, true))
            on_object.append(np.count_nonzero(lb.mask & true) >= 0.5 * lb.pixels)
        for t in label_frame(boxes, run.intrinsics, f.T_map_camera_true, f.depth_m, cfg):
            true = f.instance_ids == t.landmark_id
            if t.skipped in ("behind", "truncated", "occluded", "no_depth") or np.count_nonzero(true) < cfg.min_pixels:
                continue
            visible += 1
            found += t.landmark_id in got and _iou(got[t.landmark_id].mask, true) >= 0.5
    median, precision, recall = float(np.median(ious)), float(np.mean(on_object)), found / visible
    print(f"labels {len(ious)}: median IoU {median:.3f}, precision {precision:.3f}, recall {recall:.3f} of {visible}")
    assert len(ious) >= 80 and visible >= 80
    assert median >= 0.75 and precision >= 0.96 and recall >= 0.88
    assert math.isfinite(median)
