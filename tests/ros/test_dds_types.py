"""The DDS IDL structs are ROS 2's messages: field lists as in Humble's and Jazzy's ``.msg`` definitions (rosbags'
stores), the bytes rosbags records in a bag, and what the bridge core makes of them (no network here)."""

from __future__ import annotations

import typing
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("cyclonedds")

from cyclonedds.idl import IdlStruct
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

from app.ros import frame_messages, typestore
from app.ros._bag import RosBag
from app.ros._export import DETECTION3D_ARRAY, MARKER_ARRAY, detection3d_array, marker_array
from app.ros._idl import IDL_TYPES, CameraInfo_, Quaternion_, dds_topic, dds_type_name
from app.ros._types import to_ros
from app.ros.bridge import BridgeCore
from app.ros.dds import to_idl
from tests.ros.bags import BagSpec, write_sequence_bag
from tests.ros.helpers import TOPICS

RECORDS = [
    {"id": 3, "class_name": "bin", "footprint": {"cx": 1.0, "cy": -2.0, "length": 0.5, "width": 0.4, "yaw": 0.3},
     "z_min": 0.0, "z_max": 0.8, "confidence": 0.9},
    {"id": 7, "class_name": "bench", "footprint": {"cx": 4.0, "cy": 0.5, "length": 1.2, "width": 0.4, "yaw": -1.0},
     "z_min": 0.0, "z_max": 0.45, "confidence": 0.7},
]  # fmt: skip


def _idl_node(hint: Any) -> tuple[Any, ...]:
    """An IDL field's type in the shape of a rosbags field node (kind, detail)."""
    if isinstance(hint, type) and issubclass(hint, IdlStruct):
        return ("name", next(k for k, v in IDL_TYPES.items() if v is hint))
    if hint is str:
        return ("base", "string")
    if hint is bool:
        return ("base", "bool")
    assert typing.get_origin(hint) is typing.Annotated, hint
    meta = typing.get_args(hint)[1]
    if isinstance(meta, str):
        return ("base", meta)
    sub = _idl_node(meta.subtype)
    length = getattr(meta, "length", None)
    return ("array", sub, length) if length is not None else ("sequence", sub, 0)


def _ros_node(node: tuple[Any, Any]) -> tuple[Any, ...]:
    kind, detail = node
    if kind == Nodetype.NAME:
        return ("name", detail)
    if kind == Nodetype.BASE:
        return ("base", detail[0])
    sub, length = detail
    return ("array" if kind == Nodetype.ARRAY else "sequence", _ros_node(sub), length)


@pytest.mark.parametrize("store", [Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY])
def test_every_struct_has_the_fields_of_the_ros2_message(store: Stores) -> None:
    ros = get_typestore(store)
    ours = typestore()  # vision_msgs 4.x registered from its .msg fields
    for msgtype, cls in IDL_TYPES.items():
        defs = (ros if msgtype in ros.fielddefs else ours).fielddefs[msgtype][1]
        hints = typing.get_type_hints(cls, include_extras=True)
        assert [(n, _ros_node(node)) for n, node in defs] == [(n, _idl_node(h)) for n, h in hints.items()], msgtype
        assert cls.__idl_typename__ == dds_type_name(msgtype)
    assert dds_type_name("sensor_msgs/msg/Image") == "sensor_msgs::msg::dds_::Image_"
    assert dds_topic("/camera/color/image_raw") == "rt/camera/color/image_raw" == dds_topic("camera/color/image_raw")
    assert Quaternion_().w == 1.0 and len(CameraInfo_().k) == 9  # the .msg defaults


@pytest.mark.parametrize(
    "spec",
    [BagSpec(), BagSpec(storage="mcap", color="compressed", depth="compressedDepth"), BagSpec(depth="32FC1")],
    ids=["raw", "compressed", "32FC1"],
)
def test_a_bags_cdr_reads_into_the_structs_and_writes_back_byte_for_byte(
    ros_sequence: Path, tmp_path: Path, spec: BagSpec
) -> None:
    bag = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec(**{**vars(spec), "frames": 12}))
    seen: set[str] = set()
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for conn, _, raw in reader.messages():
            sample = IDL_TYPES[conn.msgtype].deserialize(bytes(raw))
            assert sample.serialize() == bytes(raw), conn.topic
            seen.add(conn.msgtype)
    assert {"sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage", "std_msgs/msg/String"} <= seen


def test_published_landmarks_are_the_bytes_rosbags_writes() -> None:
    store = typestore()
    for msgtype, fields in (
        (MARKER_ARRAY, marker_array(RECORDS, "map", 1_700_000_000_123_456_789, clear=True)),
        (DETECTION3D_ARRAY, detection3d_array(RECORDS, "map", 5)),
        ("geometry_msgs/msg/PoseStamped", {"header": {"frame_id": "map"}, "pose": {"position": {"x": 1.5}}}),
    ):
        ref = bytes(store.serialize_cdr(to_ros(msgtype, fields, store), msgtype))
        assert to_idl(msgtype, fields).serialize() == ref, msgtype
    markers = to_idl(MARKER_ARRAY, marker_array(RECORDS, "map", 0, clear=True)).markers
    assert [(m.ns, m.id, m.type) for m in markers[1:3]] == [("semmap_landmarks", 3, 1), ("semmap_labels", 3, 9)]
    assert markers[1].pose.orientation.w == pytest.approx(0.988771, abs=1e-6) and markers[2].text == "bin #3"


def test_bridge_core_fed_the_structs_emits_the_replays_frames(ros_sequence: Path, tmp_path: Path) -> None:
    """What the DDS bridge hands to BridgeCore (a struct per message, as read off the wire) makes the bag
    reader's frames: the same conversion and pairing code."""
    bag = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec(frames=20))
    topics = {**TOPICS, "/camera/color/image_raw": "color", "/camera/aligned_depth_to_color/image_raw": "depth"}
    core = BridgeCore("floor", use_detections=True, client="semmap ros2 dds-bridge")
    frames: list[dict[str, Any]] = []
    with AnyReader([bag], default_typestore=typestore()) as reader:
        for conn, _, raw in reader.messages():
            frames += core.push(topics[conn.topic], IDL_TYPES[conn.msgtype].deserialize(bytes(raw)))
    frames += core.flush()
    hello = core.hello()
    assert hello is not None and hello["client"] == "semmap ros2 dds-bridge"
    with RosBag(bag) as b:
        replayed = list(frame_messages(b))
    assert len(frames) == len(replayed) == 20
    keys = ("seq", "stamp_ns", "depth", "detections")
    assert [{k: f[k] for k in keys} for f in frames] == [{k: f[k] for k in keys} for f in replayed]
