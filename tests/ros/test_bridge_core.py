"""The bridge's ROS-free core, fed a bag's messages in recorded order (rosbags' classes have rclpy's
field names), produces frames that map to the engine-direct landmarks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader

from app.ros import frame_messages, typestore
from app.ros._bag import RosBag
from app.ros.bridge import BridgeCore, navigate_goal_fields
from tests.ros.bags import BagSpec, write_sequence_bag
from tests.ros.helpers import TOPICS, engine_direct, map_messages


def test_bridge_core_frames_map_to_the_engine_direct_landmarks(ros_sequence: Path, tmp_path: Path) -> None:
    bag_path = write_sequence_bag(
        ros_sequence, tmp_path / "bag", BagSpec(storage="mcap", color="compressed", depth="compressedDepth")
    )
    core = BridgeCore("floor", use_detections=True)
    frames: list[dict[str, Any]] = []
    hello = None
    with AnyReader([bag_path], default_typestore=typestore()) as reader:
        for conn, _, raw in reader.messages():
            frames += core.push(TOPICS[conn.topic], reader.deserialize(raw, conn.msgtype))
            hello = hello or core.hello()
    frames += core.flush()
    assert hello is not None and hello["camera_frame"] == "camera_color_optical_frame"
    assert hello["base_frame"] == "base_link" and core.waiting == 0
    with RosBag(bag_path) as bag:
        replayed = list(frame_messages(bag))
    assert len(frames) == len(replayed) == 60
    keys = ("seq", "stamp_ns", "depth", "detections")
    for a, b in zip(frames, replayed, strict=True):
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}
    # the same TF, cut into frames differently (the bridge waits 0.1 s for TF, the bag reader 0.5 s)
    assert [e for f in frames for e in f.get("tf", [])] == [e for f in replayed for e in f.get("tf", [])]
    got = map_messages(hello, frames).export_state()
    assert json.dumps(got) == json.dumps(engine_direct(ros_sequence).export_state())
    assert len(got["landmarks"]) >= 3  # see ros_sequence


def test_query_goal_becomes_a_navigate_to_pose_goal() -> None:
    answer = {
        "goal": {
            "header": {"frame_id": "map"},
            "pose": {"position": {"x": 1.5, "y": -2.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0.6, "w": 0.8}},
        }
    }
    fields = navigate_goal_fields(answer)
    assert fields == {
        "pose": {
            "header": {"frame_id": "map"},
            "pose": {
                "position": {"x": 1.5, "y": -2.0, "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.6, "w": 0.8},
            },
        },
        "behavior_tree": "",
    }
    assert navigate_goal_fields({"goal": None, "message": "no such landmark"}) is None
