"""Detector training data: the YOLO-seg dataset check and the Labelme converter."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from engine.classes import CLASSES
from engine.detect import convert_labelme_folder, labelme_to_yolo, validate_dataset
from engine.detect.dataset import check_label_line
from engine.errors import InputError


def _dataset(root: Path, labels: dict[str, str], images: tuple[str, ...] | None = None) -> Path:
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images/train\nval: images/val\nnames:\n{names}\n")
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
    for name in images if images is not None else tuple(labels):
        (root / "images" / f"{name}.jpg").write_bytes(b"\xff\xd8")
    for name, text in labels.items():
        (root / "labels" / f"{name}.txt").write_text(text)
    return root


def test_a_clean_dataset_passes_and_counts_instances(tmp_path: Path) -> None:
    r = validate_dataset(_dataset(tmp_path, {
        "train/a": "0 0.1 0.1 0.5 0.1 0.5 0.9\n3 0.6 0.6 0.7 0.6 0.7 0.8\n",
        "val/b": "5 0.2 0.2 0.3 0.2 0.3 0.3\n",
    }))
    assert r.ok, r.errors
    assert r.images == {"train": 1, "val": 1}
    assert r.instances["door"] == 1 and r.instances["fire_extinguisher"] == 1 and r.instances["evacuation_box"] == 1


def test_bad_polygons_class_ids_and_missing_images_are_each_reported(tmp_path: Path) -> None:
    r = validate_dataset(_dataset(tmp_path, {
        "train/a": "7 0.1 0.1 0.5 0.1 0.5 0.9\n0 0.1 0.1 0.5\n0 0.1 0.1 0.5 0.1\n0 0.1 0.1 1.5 0.1 0.5 0.9\n",
        "train/orphan": "0 0.1 0.1 0.5 0.1 0.5 0.9\n",
        "val/b": "0 0.1 0.1 0.2 0.2 0.3 0.3\n",
    }, images=("train/a", "val/b")))
    text = "\n".join(r.errors)
    assert not r.ok
    assert "a.txt:1: class id 7 out of range 0..5" in text
    assert "a.txt:2: odd number of coordinates" in text
    assert "a.txt:3: polygon has 2 points" in text
    assert "a.txt:4: coordinates must be normalised" in text
    assert "orphan.txt: label without an image" in text
    assert "b.txt:1: polygon has zero area" in text  # three collinear points


def test_missing_data_yaml_or_wrong_class_names_are_clear(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"data\.yaml"):
        validate_dataset(tmp_path)
    root = _dataset(tmp_path, {"train/a": "", "val/b": ""})
    (root / "data.yaml").write_text("path: .\ntrain: images/train\nval: images/val\nnames: [cat, dog]\n")
    r = validate_dataset(root)
    assert any("unknown class 'cat'" in e for e in r.errors)


def test_check_label_line_accepts_a_triangle() -> None:
    assert check_label_line("2 0.1 0.1 0.9 0.1 0.5 0.8", 6) is None
    assert check_label_line("x 0.1 0.1 0.9 0.1 0.5 0.8", 6) == "class id 'x' is not an integer"


def _labelme(path: Path, shapes: list[dict[str, object]], w: int = 200, h: int = 100) -> Path:
    path.write_text(json.dumps({"imagePath": "frame_01.jpg", "imageWidth": w, "imageHeight": h, "shapes": shapes}))
    return path


def test_labelme_polygons_and_rectangles_become_normalised_yolo_lines(tmp_path: Path) -> None:
    f = _labelme(tmp_path / "frame_01.json", [
        {"label": "fire_extinguisher", "shape_type": "polygon", "points": [[20, 10], [60, 10], [40, 90]]},
        {"label": "door_1", "shape_type": "rectangle", "points": [[100, 0], [150, 100]]},
    ])
    image, lines = labelme_to_yolo(f)
    assert image == "frame_01.jpg"
    assert lines[0] == "3 0.100000 0.100000 0.300000 0.100000 0.200000 0.900000"
    assert lines[1] == "0 0.500000 0.000000 0.750000 0.000000 0.750000 1.000000 0.500000 1.000000"
    counts = convert_labelme_folder(tmp_path, tmp_path / "labels")
    assert counts == {"files": 1, "instances": 2}
    assert (tmp_path / "labels" / "frame_01.txt").read_text().splitlines() == lines
    assert all(check_label_line(line, 6) is None for line in lines)


def test_labelme_unknown_label_or_line_shape_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown class 'cat'"):
        labelme_to_yolo(_labelme(tmp_path / "a.json", [{"label": "cat", "points": [[0, 0], [1, 0], [1, 1]]}]))
    with pytest.raises(InputError, match="expected polygon or rectangle"):
        labelme_to_yolo(_labelme(tmp_path / "b.json", [{"label": "door", "shape_type": "line", "points": [[0, 0]]}]))
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(InputError, match="expected a Labelme JSON"):
        labelme_to_yolo(tmp_path / "c.json")


def test_an_instance_seen_in_pieces_is_labelled_whole() -> None:
    """An open door with its lintel out of view is two jambs: the label must cover both, as one polygon
    (the earlier exporter kept the largest piece, labelling one jamb a door and the other background)."""
    import cv2
    import numpy as np

    from engine.detect.dataset import mask_polygon

    mask = np.zeros((120, 160), bool)
    mask[10:100, 20:32] = True  # left jamb
    mask[10:100, 120:134] = True  # right jamb, the larger piece
    mask[110:113, 70:73] = True  # 9 px of noise: below min_part_px, dropped
    poly = mask_polygon(mask)
    assert poly is not None
    filled = np.zeros(mask.shape, np.uint8)
    cv2.fillPoly(filled, [np.round(poly).astype(np.int32)], 1)
    both = mask.copy()
    both[110:113, 70:73] = False
    covered = (filled.astype(bool) & both).sum() / both.sum()
    assert covered > 0.97, covered
    assert filled[10:100, 20:32].mean() > 0.95 and filled[10:100, 120:134].mean() > 0.95
    # A bridge adds a 1-pixel line at most: the gap between the jambs stays background.
    assert filled[10:100, 40:110].mean() < 0.02
    assert not filled[110:113, 70:73].any()

    # Three pieces in a row: the middle one is entered by one bridge and left by another; every piece is
    # covered, the gaps are not.
    row = np.zeros((60, 200), bool)
    for x0 in (10, 80, 150):
        row[20:40, x0 : x0 + 30] = True
    p3 = mask_polygon(row)
    assert p3 is not None
    f3 = np.zeros(row.shape, np.uint8)
    cv2.fillPoly(f3, [np.round(p3).astype(np.int32)], 1)
    for x0 in (10, 80, 150):
        assert f3[20:40, x0 : x0 + 30].mean() > 0.97
    assert f3[:, 45:75].mean() < 0.02 and f3[:, 115:145].mean() < 0.02

    one = np.zeros((60, 80), bool)
    one[10:40, 10:40] = True
    square = mask_polygon(one)
    assert square is not None and len(square) == 4  # a single piece is labelled as before
