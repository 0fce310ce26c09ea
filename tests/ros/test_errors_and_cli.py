"""Bags that cannot be replayed say why and what they hold; the commands run end to end."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from app.ros import BagError, RosBag, TopicError
from engine.occupancy import OccupancyMap
from tests.ros.bags import BagSpec, write_sequence_bag

ROOT = Path(__file__).resolve().parents[2]


def _semmap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def test_bag_without_depth_lists_its_topics(ros_sequence: Path, tmp_path: Path) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "b", BagSpec(depth=None, frames=5))
    with pytest.raises(TopicError, match="no depth images") as exc:
        RosBag(bag)
    assert "/camera/color/image_raw [sensor_msgs/msg/Image]" in str(exc.value)
    assert "/camera/color/camera_info" in str(exc.value)


def test_bag_without_camera_info_lists_its_topics(ros_sequence: Path, tmp_path: Path) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "b", BagSpec(camera_info=False, frames=5))
    with pytest.raises(TopicError, match="no sensor_msgs/CameraInfo") as exc:
        RosBag(bag)
    assert "/camera/aligned_depth_to_color/image_raw [sensor_msgs/msg/Image]" in str(exc.value)


@pytest.mark.parametrize(
    "spec", [BagSpec(map_frame="world", frames=5), BagSpec(tf=False, frames=5)], ids=["world", "no-tf"]
)
def test_bag_whose_tf_never_reaches_map_names_the_frames_it_has(
    ros_sequence: Path, tmp_path: Path, spec: BagSpec
) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "b", spec)
    with pytest.raises(BagError, match="TF never connects 'map' to the camera frame 'camera_color_optical_frame'") as e:
        RosBag(bag)
    msg = str(e.value)
    assert "base_link" in msg and ("'world'" in msg) == (spec.map_frame == "world")
    if spec.map_frame == "world":  # the fix the message suggests works
        with RosBag(bag, fixed_frame="world") as ok:
            assert sum(f.T_map_camera is not None for f in ok.frames()) == 5


def test_explicit_topic_must_exist(ros_sequence: Path, tmp_path: Path) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "b", BagSpec(frames=3))
    with pytest.raises(TopicError, match="--depth-topic /nope is not in the bag"):
        RosBag(bag, depth_topic="/nope")
    with pytest.raises(TopicError, match="is sensor_msgs/msg/Image, expected sensor_msgs/msg/CameraInfo"):
        RosBag(bag, camera_info_topic="/camera/color/image_raw")


def test_offline_without_detections_maps_the_occupancy_grid_only(ros_sequence: Path, tmp_path: Path) -> None:
    from app.ros import replay_offline

    bag = write_sequence_bag(ros_sequence, tmp_path / "b", BagSpec(detections=False, frames=20))
    with RosBag(bag) as b:
        result = replay_offline(b)
    assert result.landmarks == [] and result.grid is not None and result.grid.counts()["occupied"] > 0
    assert "occupancy grid only" in " ".join(result.summary.lines())
    with RosBag(bag) as b, pytest.raises(BagError, match=r"--detector model \(or MODEL\.onnx\), drop --no-occupancy"):
        replay_offline(b, occupancy=False)  # then there is nothing to map
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "replay", str(bag), "--offline", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "o" / "map.yaml").exists() and "landmarks: 0" in out.stdout


def test_cli_replay_offline_then_export(ros_sequence: Path, tmp_path: Path) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec(storage="mcap", frames=40))
    mcap = next((tmp_path / "bag").glob("*.mcap"))  # the storage file alone replays too
    out = tmp_path / "out"
    r = _semmap("replay", str(mcap), "--offline", "--out", str(out), "--quiet", "--map", "floor-1")
    assert r.returncode == 0, r.stderr
    assert "frames used: 40 of 40 depth images" in r.stdout and "landmarks: " in r.stdout
    doc = json.loads((out / "landmarks.json").read_text())
    assert doc["map"] == "floor-1" and doc["summary"]["frames_used"] == 40
    assert doc["summary"]["landmarks"] == len(doc["landmarks"]) >= 1
    grid = OccupancyMap.load(out / "map.yaml")
    assert grid.counts()["free"] > 0 and grid.counts()["occupied"] > 0
    exp = tmp_path / "exp"
    r = _semmap("export", "ros", "--landmarks", str(out / "landmarks.json"), "--out", str(exp), "--storage", "sqlite3")
    assert r.returncode == 0, r.stderr
    assert f"{len(doc['landmarks'])} landmarks exported" in r.stdout
    assert OccupancyMap.load(exp / "map.yaml").counts() == grid.counts()
    assert (exp / "landmarks_bag" / "metadata.yaml").exists() and (exp / "semantic_rectangles.yaml").exists()
    assert bag.exists()


def test_cli_errors_are_one_line_with_exit_code_2(ros_sequence: Path, tmp_path: Path) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "b", BagSpec(depth=None, frames=3))
    r = _semmap("replay", str(bag), "--offline", "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert r.stderr.startswith("semmap: error: the bag has no depth images") and "/camera/color/image_raw" in r.stderr
    r = _semmap("replay", str(bag))
    assert r.returncode == 2 and "exactly one of --url" in r.stderr
    if importlib.util.find_spec("rclpy") is None:  # true here and in CI: nothing ROS 2 is installed
        r = _semmap("ros2", "bridge", "--url", "ws://127.0.0.1:1", "--map", "m")
        assert r.returncode == 2 and "needs rclpy" in r.stderr


def test_a_fixed_frame_that_is_not_z_up_is_refused_and_up_maps_it(ros_sequence: Path, tmp_path: Path) -> None:
    """The patrol recorded in a y-up world (the map on its side, as 7-Scenes' world is): refused, naming the fix,
    online and offline, with nothing written; with --up y the map equals the z-up recording's."""
    from app.ros import replay_offline

    spec = BagSpec(detections=True, frames=30)
    upright = write_sequence_bag(ros_sequence, tmp_path / "z", spec)
    sideways = write_sequence_bag(ros_sequence, tmp_path / "y", replace(spec, world_up="y"))
    with RosBag(sideways) as b, pytest.raises(BagError, match=r"'map' is not z-up.*--up y"):
        replay_offline(b)
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "replay", str(sideways), "--offline", "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 2 and "not z-up" in out.stderr and not (tmp_path / "o" / "map.yaml").exists()
    with RosBag(upright) as b:
        want = replay_offline(b)
    with RosBag(sideways) as b:
        got = replay_offline(b, up="y")
    assert [lm.class_name for lm in got.landmarks] == [lm.class_name for lm in want.landmarks]
    for a, w in zip(got.landmarks, want.landmarks, strict=True):
        assert math.dist(a.position, w.position) < 1e-6
    assert got.grid is not None and want.grid is not None and (got.grid.data == want.grid.data).all()
