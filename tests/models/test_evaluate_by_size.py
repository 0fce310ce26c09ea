"""`semmap model eval --by-size`: COCO-style mask AP50 per object size through semmap's own detector."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest

from engine.detect.onnx_detector import resolve_model_path
from engine.sim.dataset import export_yolo_seg
from models.evaluate import SIZE_RANGES, _ap101, _label_dir, evaluate_by_size, match_in_range


def test_ap101_matches_a_hand_computed_ranking() -> None:
    assert _ap101([1, 1], [0.9, 0.8], 2) == pytest.approx(1.0)
    # TP, FP, TP over 2 objects: precision 1 up to recall 0.5 (51 of the 101 points), 2/3 beyond (50 points).
    assert _ap101([1, 0, 1], [0.9, 0.8, 0.7], 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    # The ranking is by score, not by the order given.
    assert _ap101([1, 0, 1], [0.7, 0.8, 0.9], 2) == pytest.approx((51 + 50 * 2 / 3) / 101)
    assert _ap101([1], [0.5], 4) == pytest.approx(26 / 101)  # recall 0.25 at best
    assert _ap101([], [], 3) == 0.0
    assert math.isnan(_ap101([], [], 0))


def test_matching_in_a_size_range_follows_cocoeval() -> None:
    small = (0.0, 100.0)
    # Two detections on one object: the higher score is the TP, the other a FP (whatever the input order).
    assert match_in_range([[0.6], [0.9]], [50], [50, 50], [0.3, 0.8], *small) == ([(0.8, 1), (0.3, 0)], 1)
    # A detection on an object of another size is ignored, not a FP; the object is not counted.
    assert match_in_range([[0.9]], [500], [500], [0.8], *small) == ([], 0)
    # Unmatched detections count as FP only when their own area is in the range.
    assert match_in_range([[0.1], [0.1]], [50], [50, 500], [0.8, 0.7], *small) == ([(0.8, 0)], 1)
    # Overlapping an in-range object (IoU 0.6) and a larger, ignored one (IoU 0.9): the in-range one is taken.
    assert match_in_range([[0.9, 0.6]], [500, 50], [60], [0.8], *small) == ([(0.8, 1)], 1)
    # Below the IoU threshold nothing matches.
    assert match_in_range([[0.49]], [50], [50], [0.8], *small, iou=0.5) == ([(0.8, 0)], 1)
    # Sizes are half-open: 100 px is not small.
    assert match_in_range([[0.9]], [100], [100], [0.8], *small) == ([], 0)


def test_labels_are_found_where_ultralytics_looks() -> None:
    assert _label_dir(Path("/d/images/val")) == Path("/d/labels/val")
    assert _label_dir(Path("/d/valid/images")) == Path("/d/valid/labels")
    with pytest.raises(SystemExit, match="no 'images' folder"):
        _label_dir(Path("/d/pictures/val"))


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "d"
    export_yolo_seg(out, n_images=8, val_fraction=0.5, images_per_building=4)
    return out


def test_sizes_partition_the_instances_and_wrong_labels_score_lower(tiny_dataset: Path, tmp_path: Path) -> None:
    model = resolve_model_path("model")
    good = evaluate_by_size(model, tiny_dataset / "data.yaml")
    ranges = good["mask_ap50"]
    assert good["images"] == 4 and good["instances"] > 0
    assert ranges["all"]["instances"] == good["instances"]
    assert sum(ranges[r]["instances"] for r in ("small", "medium", "large")) == good["instances"]
    for r in SIZE_RANGES:
        for v in ranges[r]["per_class"].values():
            assert v["ap50"] is None or 0.0 <= v["ap50"] <= 1.0
    assert ranges["all"]["mAP50"] is not None and ranges["all"]["mAP50"] > 0.2

    # The same images with every label moved to another class: the detector's masks now match nothing.
    bad = tmp_path / "bad"
    shutil.copytree(tiny_dataset, bad)
    (bad / "data.yaml").write_text((tiny_dataset / "data.yaml").read_text().replace(str(tiny_dataset), str(bad)))
    for f in (bad / "labels" / "val").glob("*.txt"):
        lines = [ln.split(" ", 1) for ln in f.read_text().splitlines()]
        f.write_text("".join(f"{(int(c) + 1) % 6} {rest}\n" for c, rest in lines))
    wrong = evaluate_by_size(model, bad / "data.yaml")
    assert wrong["instances"] == good["instances"]
    assert wrong["mask_ap50"]["all"]["mAP50"] < 0.5 * ranges["all"]["mAP50"]


def test_by_size_refuses_a_checkpoint_and_a_dataset_without_labels(tiny_dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match=r"needs an \.onnx file"):
        evaluate_by_size(Path("w.pt"), tiny_dataset / "data.yaml")
    bare = tmp_path / "bare"
    shutil.copytree(tiny_dataset, bare)
    (bare / "data.yaml").write_text((tiny_dataset / "data.yaml").read_text().replace(str(tiny_dataset), str(bare)))
    shutil.rmtree(bare / "labels" / "val")
    with pytest.raises(SystemExit, match="no label files"):
        evaluate_by_size(resolve_model_path("model"), bare / "data.yaml")


def test_by_size_scores_the_detector_run_sliced_too(tiny_dataset: Path) -> None:
    from engine.detect.slicing import Slicing

    model = resolve_model_path("model")
    one = evaluate_by_size(model, tiny_dataset / "data.yaml")
    sliced = evaluate_by_size(model, tiny_dataset / "data.yaml", slicing=Slicing())
    assert (one["slicing"], sliced["slicing"]) == (None, "2x0.6")
    assert sliced["instances"] == one["instances"]
    assert sliced["mask_ap50"]["all"]["mAP50"] is not None and sliced["mask_ap50"]["all"]["mAP50"] > 0.2
    # the tiles only add small objects and hand small ones a finer mask: a large object's score is the whole frame's
    assert sliced["mask_ap50"] != one["mask_ap50"]


def test_sweep_slicing_scores_each_setting_and_refuses_a_bad_one(tiny_dataset: Path, tmp_path: Path) -> None:
    import json

    from models.sweep_slicing import main, parse_setting

    assert parse_setting("2x0.6/128").max_side == 128.0 and parse_setting("3x0.5").grid == 3
    out = tmp_path / "s.json"
    assert main(["--weights", str(resolve_model_path("model")), "--data", str(tiny_dataset),
                 "--settings", "2x0.6/160", "--json", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [(r["setting"], r["slicing"], r["max_side"]) for r in runs] == [("off", None, None),
                                                                          ("2x0.6/160", "2x0.6", 160.0)]
    assert all(r["mask_ap50"]["all"]["mAP50"] > 0.2 for r in runs)
    with pytest.raises(SystemExit, match="GRIDxTILE"):
        main(["--weights", "m.onnx", "--data", str(tiny_dataset), "--settings", "2x0.6/big"])


def test_model_eval_by_size_only_runs_without_the_training_environment(
    tiny_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    from app.cli import main

    monkeypatch.setenv("SEMMAP_TRAIN_PYTHON", str(tmp_path / "no-such-python"))
    out = tmp_path / "e.json"
    model = str(resolve_model_path("model"))
    assert main(["model", "eval", "--weights", model, "--data", str(tiny_dataset), "--by-size-only",
                 "--slices", "2x0.6", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["weights"] == model and got["mask_ap50_by_size"]["slicing"] is None
    assert [z["slicing"] for z in got["mask_ap50_by_size_sliced"]] == ["2x0.6"]
    # without --by-size-only it still needs the training environment, and says so
    assert main(["model", "eval", "--weights", model, "--data", str(tiny_dataset)]) == 2
