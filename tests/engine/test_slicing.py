"""Sliced inference: tiles, the merge rules (hand-built detections), and the shipped model run sliced."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.detect.onnx_detector import OnnxDetector
from engine.detect.slicing import Slicing
from engine.detections import Detections
from engine.errors import InputError

WEIGHTS = Path(__file__).parents[2] / "models" / "weights"


def test_default_tiles_cover_a_640x480_frame_with_overlap() -> None:
    s = Slicing()
    wins = s.windows(480, 640)
    assert wins == [(0, 0, 384, 288), (256, 0, 384, 288), (0, 192, 384, 288), (256, 192, 384, 288)]
    covered = np.zeros((480, 640), int)
    for x, y, w, h in wins:
        covered[y:y + h, x:x + w] += 1
    assert covered.min() == 1 and covered.max() == 4
    assert s.passes == 5 and s.spec == "2x0.6"
    assert len(Slicing(grid=3, tile=0.5).windows(480, 640)) == 9


def test_slicing_specs_parse_and_bad_ones_say_why() -> None:
    assert Slicing.parse("off") is None and Slicing.parse(None) is None and Slicing.parse("") is None
    assert Slicing.parse("on") == Slicing()
    assert Slicing.parse("3x0.5") == Slicing(grid=3, tile=0.5)
    with pytest.raises(InputError, match="GRIDxTILE"):
        Slicing.parse("2x")
    with pytest.raises(InputError, match="leave gaps"):
        Slicing.parse("1x0.5")
    with pytest.raises(InputError, match="tile must be"):
        Slicing.parse("2x1.5")


def _box_mask(h: int, w: int, box: tuple[int, int, int, int]) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[box[1]:box[3], box[0]:box[2]] = True
    return m


def _dets(h: int, w: int, rows: list[tuple[str, float, tuple[int, int, int, int]]]) -> Detections:
    return Detections(
        tuple(r[0] for r in rows),
        np.asarray([r[1] for r in rows], np.float32),
        np.asarray([r[2] for r in rows], np.float32).reshape(-1, 4),
        np.asarray([_box_mask(h, w, r[2]) for r in rows], bool).reshape(-1, h, w),
    )


def test_merge_keeps_whole_small_tile_objects_once_and_prefers_them_to_the_coarse_full_frame_view() -> None:
    s = Slicing(grid=2, tile=0.6, max_side=30, margin=2, iou=0.5)
    H = W = 100
    assert s.windows(H, W) == [(0, 0, 60, 60), (40, 0, 60, 60), (0, 40, 60, 60), (40, 40, 60, 60)]
    full = _dets(H, W, [("door", 0.5, (10, 10, 20, 30)), ("bench", 0.9, (0, 50, 100, 100))])
    tiles = [
        ((0, 0, 60, 60), _dets(60, 60, [
            ("door", 0.7, (10, 10, 19, 30)),  # the full frame's door, seen finer: replaces it
            ("fire_extinguisher", 0.8, (50, 20, 59, 30)),  # ends 1 px from the tile's inner right edge: cut, dropped
            ("fire_extinguisher", 0.6, (44, 5, 52, 15)),  # seen by the next tile too
        ])),
        ((40, 0, 60, 60), _dets(60, 60, [
            ("fire_extinguisher", 0.4, (10, 20, 19, 30)),  # the cut one above, whole here: kept
            ("fire_extinguisher", 0.65, (4, 5, 12, 15)),  # the copy of (44, 5, 52, 15): the better one stays
        ])),
        ((40, 40, 60, 60), _dets(60, 60, [("bench", 0.95, (5, 5, 50, 50))])),  # 45 px: left to the full frame
        ((0, 40, 60, 60), Detections.empty(60, 60)),
    ]
    out = s.merge(full, tiles)
    assert out.class_names == ("bench", "door", "fire_extinguisher", "fire_extinguisher")
    np.testing.assert_allclose(out.scores, [0.9, 0.7, 0.65, 0.4], rtol=1e-6)
    np.testing.assert_array_equal(out.xyxy, [[0, 50, 100, 100], [10, 10, 19, 30], [44, 5, 52, 15], [50, 20, 59, 30]])
    assert out.masks.shape == (4, H, W)
    for k in range(4):  # every mask pasted where its tile lies: the box's pixels exactly
        x0, y0, x1, y1 = out.xyxy[k].astype(int)
        np.testing.assert_array_equal(out.masks[k], _box_mask(H, W, (x0, y0, x1, y1)))


def test_a_tile_object_takes_the_higher_score_of_the_full_frame_view_it_replaces() -> None:
    s = Slicing(grid=2, tile=0.6, max_side=30)
    full = _dets(100, 100, [("door", 0.8, (10, 10, 20, 30))])
    out = s.merge(full, [((0, 0, 60, 60), _dets(60, 60, [("door", 0.3, (10, 11, 20, 30))]))])
    assert len(out) == 1 and out.scores[0] == pytest.approx(0.8)
    np.testing.assert_array_equal(out.xyxy[0], [10, 11, 20, 30])  # the tile's box and mask
    # a large full-frame object is never replaced, and another class never suppresses it
    big = _dets(100, 100, [("door", 0.8, (10, 10, 50, 60))])
    out = s.merge(big, [((0, 0, 60, 60), _dets(60, 60, [("bench", 0.9, (10, 10, 30, 30))]))])
    assert out.class_names == ("bench", "door")


def test_merge_of_nothing_is_empty_and_wrong_tile_masks_are_refused() -> None:
    s = Slicing()
    out = s.merge(Detections.empty(480, 640), [(w, Detections.empty(w[3], w[2])) for w in s.windows(480, 640)])
    assert len(out) == 0 and out.masks.shape == (0, 480, 640)
    with pytest.raises(InputError, match="masks of shape"):
        s.merge(Detections.empty(480, 640), [((0, 0, 384, 288), Detections.empty(480, 640))])


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    from tests.engine.helpers import validation_frames

    return validation_frames(n=6, step=300)


def test_the_shipped_model_run_sliced_finds_more_and_keeps_frame_masks(frames: list[np.ndarray]) -> None:
    path = WEIGHTS / "msyolo-320.onnx"
    single = OnnxDetector(path, conf=0.3, threads=2)
    sliced = OnnxDetector(path, conf=0.3, threads=2, slicing=Slicing())
    n_single = n_sliced = 0
    for img in frames:
        a, b = single(img), sliced(img)
        n_single += len(a)
        n_sliced += len(b)
        assert b.masks.shape[1:] == img.shape[:2]
        assert (b.scores >= 0.3).all()
        for k in range(len(b)):  # each mask inside its box, pasted where the object is
            ys, xs = np.nonzero(b.masks[k])
            if len(xs):
                x0, y0, x1, y1 = b.xyxy[k]
                assert xs.min() >= np.floor(x0) and xs.max() < np.ceil(x1)
                assert ys.min() >= np.floor(y0) and ys.max() < np.ceil(y1)
        strong, _ = sliced.detect_split(img, 0.2)  # the registrar's call gives the same strong detections
        assert strong.class_names == b.class_names
        np.testing.assert_allclose(strong.scores, b.scores)
    assert n_single >= 5, f"too few detections ({n_single}) to compare"
    assert n_sliced >= n_single, f"sliced found {n_sliced}, the whole frame alone {n_single}"
