"""ROS 2 without ROS: bags (rosbags), the live bridge's conversion code, ROS-native exports.

Everything here but :mod:`app.ros.bridge` runs without a ROS installation; messages are rosbags'
classes, which carry ROS 2's field names, so the bridge feeds rclpy messages to the same functions.
"""

from app.ros._bag import BagError, BagFrame, BagStats, FrameAssembler, RosBag, StaticCamera
from app.ros._convert import (
    RosConversionError,
    TFSample,
    color_from_message,
    compressed_depth_data,
    depth_from_message,
    detections_from_json,
    detections_json,
    intrinsics_from_camera_info,
    stamp_ns,
    tf_samples,
    transform_stamped,
)
from app.ros._export import (
    DETECTIONS3D_TOPIC,
    MARKERS_TOPIC,
    detection3d_array,
    landmark_record,
    load_records,
    marker_array,
    paper_rectangles,
    write_bag,
    write_exports,
)
from app.ros._replay import (
    OfflineResult,
    ReplaySummary,
    bag_hello,
    ensure_server_map,
    frame_messages,
    replay_offline,
    replay_online,
    write_offline,
)
from app.ros._topics import DETECTIONS_TOPIC, TopicError, TopicPlan, plan_topics
from app.ros._types import VISION_MSGS, to_dict, to_ros, typestore

__all__ = [
    "DETECTIONS3D_TOPIC",
    "DETECTIONS_TOPIC",
    "MARKERS_TOPIC",
    "VISION_MSGS",
    "BagError",
    "BagFrame",
    "BagStats",
    "FrameAssembler",
    "OfflineResult",
    "ReplaySummary",
    "RosBag",
    "RosConversionError",
    "StaticCamera",
    "TFSample",
    "TopicError",
    "TopicPlan",
    "bag_hello",
    "color_from_message",
    "compressed_depth_data",
    "depth_from_message",
    "detection3d_array",
    "detections_from_json",
    "detections_json",
    "ensure_server_map",
    "frame_messages",
    "intrinsics_from_camera_info",
    "landmark_record",
    "load_records",
    "marker_array",
    "paper_rectangles",
    "plan_topics",
    "replay_offline",
    "replay_online",
    "stamp_ns",
    "tf_samples",
    "to_dict",
    "to_ros",
    "transform_stamped",
    "typestore",
    "write_bag",
    "write_exports",
    "write_offline",
]
