"""`semmap model eval --negatives DIR`: false objects per image on real images that hold none of our classes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2

from engine.detect.onnx_detector import OnnxDetector, resolve_model_path

REPO = Path(__file__).resolve().parents[2]


def _semmap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


def test_negatives_count_every_detection_on_real_frames(fixtures: Path, tmp_path: Path) -> None:
    """The fixtures' real RGB-D colour frames (a room without our classes), in a nested folder with a PNG copy:
    every image is read, and the counts are the shipped detector's own detections at its tuned thresholds."""
    src = sorted((fixtures / "redwood-rgbd" / "color").glob("*.jpg"))
    assert len(src) >= 3
    nested = tmp_path / "neg" / "room"
    nested.mkdir(parents=True)
    for p in src:
        shutil.copy(p, nested / p.name)
    cv2.imwrite(str(tmp_path / "neg" / "again.png"), cv2.imread(str(src[0])))
    weights = resolve_model_path("model")
    out = tmp_path / "neg.json"
    r = _semmap("model", "eval", "--weights", str(weights), "--negatives", str(tmp_path / "neg"), "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "false objects per image" in r.stdout
    res = json.loads(out.read_text())
    assert res["images"] == len(src) + 1
    det = OnnxDetector(weights, threads=2)
    expected: dict[str, int] = {c: 0 for c in det.class_names}
    for p in [*src, src[0]]:
        for name in det(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)).class_names:
            expected[name] += 1
    assert res["false_objects"] == sum(expected.values())
    assert res["per_class_per_image"] == {c: n / res["images"] for c, n in expected.items()}
    assert res["false_objects_per_image"] == sum(expected.values()) / res["images"]
    assert res["meets_target"] == (res["false_objects_per_image"] <= res["target_per_image"])
    assert len(res["worst"]) == res["images_with_false_objects"] <= res["images"]


def test_negatives_refuse_what_they_cannot_score(tmp_path: Path) -> None:
    weights = str(resolve_model_path("model"))
    r = _semmap("model", "eval", "--weights", weights)
    assert r.returncode == 2 and "--negatives" in r.stderr and "--data" in r.stderr
    r = _semmap("model", "eval", "--weights", weights, "--negatives", str(tmp_path))
    assert r.returncode != 0 and "no .jpg/.jpeg/.png images" in r.stderr
    r = _semmap("model", "eval", "--weights", weights, "--negatives", str(tmp_path / "missing"))
    assert r.returncode != 0 and "is not a folder" in r.stderr
