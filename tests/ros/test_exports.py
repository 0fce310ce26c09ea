"""Exports read back with rosbags (and the paper's loader) and match the landmarks they came from."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader

from app.ros import RosBag, landmark_record, replay_offline, typestore, write_exports
from engine.io.paper import load_paper_rectangles
from engine.transforms import quaternion_to_matrix
from tests.ros.bags import BagSpec, write_sequence_bag

FIXTURE = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "paper-map1" / "semantic_rectangles.yaml"


@pytest.fixture(scope="module")
def records(ros_sequence: Path, tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    bag_path = write_sequence_bag(ros_sequence, tmp_path_factory.mktemp("exp") / "bag", BagSpec(color=None))
    with RosBag(bag_path) as bag:
        out = [landmark_record(lm) for lm in replay_offline(bag, occupancy=False).landmarks]
    assert len(out) >= 3  # see ros_sequence
    return out


def _yaw(q: dict[str, float]) -> float:
    R = quaternion_to_matrix([q["x"], q["y"], q["z"], q["w"]])
    return math.atan2(R[1, 0], R[0, 0])


def _same_angle(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, math.pi)) < 1e-9  # a footprint's yaw is defined modulo pi


def _check_box(r: dict[str, Any], pose: dict[str, Any], size: dict[str, float]) -> None:
    fp = r["footprint"]
    p = pose["position"]
    assert (p["x"], p["y"], p["z"]) == pytest.approx((fp["cx"], fp["cy"], (r["z_min"] + r["z_max"]) / 2), abs=1e-9)
    assert (size["x"], size["y"], size["z"]) == pytest.approx((fp["length"], fp["width"], r["z_max"] - r["z_min"]))
    assert _same_angle(_yaw(pose["orientation"]), fp["yaw"])


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_exported_bag_reads_back_as_the_landmarks(records: list[dict[str, Any]], tmp_path: Path, storage: str) -> None:
    paths = write_exports(records, tmp_path, "map", 1_700_000_000_000_000_000, storage)
    assert {p.name for p in paths} >= {"landmarks_bag", "detections3d.json", "markers.yaml", "semantic_rectangles.yaml"}
    got: dict[str, Any] = {}
    with AnyReader([tmp_path / "landmarks_bag"], default_typestore=typestore()) as reader:
        for conn, t, raw in reader.messages():
            got[conn.topic] = (conn.msgtype, t, reader.deserialize(raw, conn.msgtype))
    assert set(got) == {"/semmap/landmarks/markers", "/semmap/landmarks/detections"}
    msgtype, t, dets = got["/semmap/landmarks/detections"]
    assert msgtype == "vision_msgs/msg/Detection3DArray" and t == 1_700_000_000_000_000_000
    assert dets.header.frame_id == "map" and dets.header.stamp.sec == 1_700_000_000
    assert len(dets.detections) == len(records)
    from app.ros import to_dict

    for r, d in zip(records, dets.detections, strict=True):
        d = to_dict(d)
        assert d["id"] == str(r["id"])
        assert d["results"][0]["hypothesis"] == {"class_id": r["class_name"], "score": pytest.approx(r["confidence"])}
        _check_box(r, d["bbox"]["center"], d["bbox"]["size"])
    _, _, marks = got["/semmap/landmarks/markers"]
    cubes = [to_dict(m) for m in marks.markers if m.type == 1]
    texts = [m for m in marks.markers if m.type == 9]
    assert [m["id"] for m in cubes] == [r["id"] for r in records] and len(texts) == len(records)
    for r, m in zip(records, cubes, strict=True):
        _check_box(r, m["pose"], m["scale"])
        assert m["header"]["frame_id"] == "map"
    # the dumps are the same messages
    for stem, topic in (("detections3d", "/semmap/landmarks/detections"), ("markers", "/semmap/landmarks/markers")):
        js = json.loads((tmp_path / f"{stem}.json").read_text())
        ym = yaml.safe_load((tmp_path / f"{stem}.yaml").read_text())
        assert js == ym
        assert js["message"] == json.loads(json.dumps(to_dict(got[topic][2])))


def test_semantic_rectangles_load_with_the_paper_reader(records: list[dict[str, Any]], tmp_path: Path) -> None:
    write_exports(records, tmp_path)
    back = load_paper_rectangles(tmp_path / "semantic_rectangles.yaml")
    assert [b.label for b in back] == [r["class_name"] for r in records]
    for r, b in zip(records, back, strict=True):
        fp, got = r["footprint"], b.landmark.footprint
        assert (got.cx, got.cy, got.length, got.width) == pytest.approx(
            (fp["cx"], fp["cy"], fp["length"], fp["width"]), abs=1e-9
        )
        assert _same_angle(got.yaw, fp["yaw"])
        assert (b.landmark.z_min, b.landmark.z_max) == pytest.approx((r["z_min"], r["z_max"]))
    doc = yaml.safe_load((tmp_path / "semantic_rectangles.yaml").read_text())
    outline = doc["markers"][0]
    assert outline["type"] == 4 and len(outline["points"]) == 5 and outline["points"][0] == outline["points"][-1]


def test_the_papers_own_rectangles_survive_a_round_trip(tmp_path: Path) -> None:
    """The fixture (the paper's real saved map) -> records -> our semantic_rectangles.yaml -> the same 6."""
    if not FIXTURE.exists():
        pytest.skip(f"fixture {FIXTURE} missing")
    paper = load_paper_rectangles(FIXTURE)
    recs = [landmark_record(p.landmark) for p in paper]
    write_exports(recs, tmp_path)
    back = load_paper_rectangles(tmp_path / "semantic_rectangles.yaml")
    assert len(back) == len(paper) == 6
    for a, b in zip(paper, back, strict=True):
        fa, fb = a.landmark.footprint, b.landmark.footprint
        assert a.landmark.class_name == b.landmark.class_name
        np.testing.assert_allclose([fa.cx, fa.cy, fa.length, fa.width], [fb.cx, fb.cy, fb.length, fb.width], atol=1e-9)
        assert fa.iou(fb) > 0.999
