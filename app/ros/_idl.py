"""ROS 2 message types as DDS IDL structs (``cyclonedds.idl``): what a ROS 2 node puts on the wire.

ROS 2 maps ``pkg/msg/Type`` to the DDS type ``pkg::msg::dds_::Type_`` and the topic ``/name`` to
``rt/name``; every message is a final struct, sent as XCDR1 (plain CDR, little endian here). The
field lists below are the ``.msg`` definitions of ROS 2 Humble (identical in Jazzy for every type
here: ``tests/ros/test_dds_types.py`` compares them with rosbags' Humble and Jazzy stores and
checks that a sample serialises to the bytes rosbags writes into a bag); ``vision_msgs`` is 4.x,
as :data:`app.ros._types.VISION_MSGS`. The field names are ROS 2's, so a received sample goes to
the same conversion functions as a bag's message (:mod:`app.ros._convert`).

``uint8[]`` fields (image and mesh payloads) are declared ``sequence<uint8>`` (so the type's
XTypes description is ROS 2's) but travel as Python ``bytes``: the same bytes on the wire,
without a Python int per pixel. Importing this module needs the ``cyclonedds`` package.
"""

from dataclasses import dataclass, field
from typing import Any

import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as t
from cyclonedds.idl import IdlStruct
from cyclonedds.idl._machinery import PlainCdrV2SequenceOfPrimitiveMachine


# --------------------------------------------------------------------------- builtin_interfaces, std_msgs
@dataclass
@annotate.final
class Time_(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
@annotate.final
class Duration_(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
@annotate.final
class Header_(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time_ = field(default_factory=Time_)
    frame_id: str = ""


@dataclass
@annotate.final
class String_(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
@annotate.final
class ColorRGBA_(IdlStruct, typename="std_msgs::msg::dds_::ColorRGBA_"):
    r: t.float32 = 0.0
    g: t.float32 = 0.0
    b: t.float32 = 0.0
    a: t.float32 = 0.0


# --------------------------------------------------------------------------- geometry_msgs
@dataclass
@annotate.final
class Vector3_(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
@annotate.final
class Point_(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
@annotate.final
class Quaternion_(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
@annotate.final
class Pose_(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point_ = field(default_factory=Point_)
    orientation: Quaternion_ = field(default_factory=Quaternion_)


@dataclass
@annotate.final
class PoseStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header_ = field(default_factory=Header_)
    pose: Pose_ = field(default_factory=Pose_)


@dataclass
@annotate.final
class PoseWithCovariance_(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose_ = field(default_factory=Pose_)
    covariance: t.array[t.float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
@annotate.final
class Transform_(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3_ = field(default_factory=Vector3_)
    rotation: Quaternion_ = field(default_factory=Quaternion_)


@dataclass
@annotate.final
class TransformStamped_(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header_ = field(default_factory=Header_)
    child_frame_id: str = ""
    transform: Transform_ = field(default_factory=Transform_)


@dataclass
@annotate.final
class TFMessage_(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: t.sequence[TransformStamped_] = field(default_factory=list)


# --------------------------------------------------------------------------- sensor_msgs
@dataclass
@annotate.final
class Image_(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header_ = field(default_factory=Header_)
    height: t.uint32 = 0
    width: t.uint32 = 0
    encoding: str = ""
    is_bigendian: t.uint8 = 0
    step: t.uint32 = 0
    data: t.sequence[t.uint8] = b""  # type: ignore[assignment]


@dataclass
@annotate.final
class CompressedImage_(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header_ = field(default_factory=Header_)
    format: str = ""
    data: t.sequence[t.uint8] = b""  # type: ignore[assignment]


@dataclass
@annotate.final
class RegionOfInterest_(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: t.uint32 = 0
    y_offset: t.uint32 = 0
    height: t.uint32 = 0
    width: t.uint32 = 0
    do_rectify: bool = False


@dataclass
@annotate.final
class CameraInfo_(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header_ = field(default_factory=Header_)
    height: t.uint32 = 0
    width: t.uint32 = 0
    distortion_model: str = ""
    d: t.sequence[t.float64] = field(default_factory=list)
    k: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    r: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    p: t.array[t.float64, 12] = field(default_factory=lambda: [0.0] * 12)
    binning_x: t.uint32 = 0
    binning_y: t.uint32 = 0
    roi: RegionOfInterest_ = field(default_factory=RegionOfInterest_)


# --------------------------------------------------------------------------- visualization_msgs
@dataclass
@annotate.final
class UVCoordinate_(IdlStruct, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
    u: t.float32 = 0.0
    v: t.float32 = 0.0


@dataclass
@annotate.final
class MeshFile_(IdlStruct, typename="visualization_msgs::msg::dds_::MeshFile_"):
    filename: str = ""
    data: t.sequence[t.uint8] = b""  # type: ignore[assignment]


@dataclass
@annotate.final
class Marker_(IdlStruct, typename="visualization_msgs::msg::dds_::Marker_"):
    header: Header_ = field(default_factory=Header_)
    ns: str = ""
    id: t.int32 = 0
    type: t.int32 = 0
    action: t.int32 = 0
    pose: Pose_ = field(default_factory=Pose_)
    scale: Vector3_ = field(default_factory=Vector3_)
    color: ColorRGBA_ = field(default_factory=ColorRGBA_)
    lifetime: Duration_ = field(default_factory=Duration_)
    frame_locked: bool = False
    points: t.sequence[Point_] = field(default_factory=list)
    colors: t.sequence[ColorRGBA_] = field(default_factory=list)
    texture_resource: str = ""
    texture: CompressedImage_ = field(default_factory=CompressedImage_)
    uv_coordinates: t.sequence[UVCoordinate_] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_file: MeshFile_ = field(default_factory=MeshFile_)
    mesh_use_embedded_materials: bool = False


@dataclass
@annotate.final
class MarkerArray_(IdlStruct, typename="visualization_msgs::msg::dds_::MarkerArray_"):
    markers: t.sequence[Marker_] = field(default_factory=list)


# --------------------------------------------------------------------------- vision_msgs (4.x)
@dataclass
@annotate.final
class ObjectHypothesis_(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesis_"):
    class_id: str = ""
    score: t.float64 = 0.0


@dataclass
@annotate.final
class ObjectHypothesisWithPose_(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesisWithPose_"):
    hypothesis: ObjectHypothesis_ = field(default_factory=ObjectHypothesis_)
    pose: PoseWithCovariance_ = field(default_factory=PoseWithCovariance_)


@dataclass
@annotate.final
class BoundingBox3D_(IdlStruct, typename="vision_msgs::msg::dds_::BoundingBox3D_"):
    center: Pose_ = field(default_factory=Pose_)
    size: Vector3_ = field(default_factory=Vector3_)


@dataclass
@annotate.final
class Detection3D_(IdlStruct, typename="vision_msgs::msg::dds_::Detection3D_"):
    header: Header_ = field(default_factory=Header_)
    results: t.sequence[ObjectHypothesisWithPose_] = field(default_factory=list)
    bbox: BoundingBox3D_ = field(default_factory=BoundingBox3D_)
    id: str = ""


@dataclass
@annotate.final
class Detection3DArray_(IdlStruct, typename="vision_msgs::msg::dds_::Detection3DArray_"):
    header: Header_ = field(default_factory=Header_)
    detections: t.sequence[Detection3D_] = field(default_factory=list)


# --------------------------------------------------------------------------- names, octets
IDL_TYPES: dict[str, type[IdlStruct]] = {
    cls.__idl_typename__.replace("::dds_::", "/").replace("::", "/").rstrip("_"): cls
    for cls in (
        Time_, Duration_, Header_, String_, ColorRGBA_, Vector3_, Point_, Quaternion_, Pose_, PoseStamped_,
        PoseWithCovariance_, Transform_, TransformStamped_, TFMessage_, Image_, CompressedImage_,
        RegionOfInterest_, CameraInfo_, UVCoordinate_, MeshFile_, Marker_, MarkerArray_, ObjectHypothesis_,
        ObjectHypothesisWithPose_, BoundingBox3D_, Detection3D_, Detection3DArray_,
    )
}  # fmt: skip
"""ROS 2 names (``sensor_msgs/msg/Image``) to their IDL structs (``sensor_msgs::msg::dds_::Image_``)."""


def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (how ROS 2 names its DDS types)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def dds_topic(topic: str) -> str:
    """``/camera/color/image_raw`` -> ``rt/camera/color/image_raw`` (ROS 2's prefix for topics)."""
    return "rt/" + topic.lstrip("/")


class _Octets(PlainCdrV2SequenceOfPrimitiveMachine):  # type: ignore[misc]
    """``sequence<uint8>`` read into and written from ``bytes``: the wire format of the stock machine
    (uint32 length at 4-byte alignment, then the bytes), one copy instead of a list of ints."""

    def __init__(self) -> None:
        super().__init__(t.uint8)

    def serialize(self, buffer: Any, value: Any, *args: Any, **kwargs: Any) -> None:
        data = value if isinstance(value, bytes | bytearray) else memoryview(value).tobytes()
        buffer.align(4)
        buffer.write("I", 4, len(data))
        buffer.write_bytes(data)

    def deserialize(self, buffer: Any, *args: Any, **kwargs: Any) -> bytes:
        buffer.align(4)
        n = buffer.read("I", 4)
        return bytes(buffer.read_bytes(n))

    def default_initialize(self) -> bytes:
        return b""


def _use_octets(cls: type[IdlStruct], name: str) -> None:
    idl = cls.__idl__  # type: ignore[attr-defined]
    idl.populate()
    for machine in (idl.v1_machine, idl.v2_machine):
        if not isinstance(machine.members_machines[name], PlainCdrV2SequenceOfPrimitiveMachine):
            raise TypeError(f"{cls.__name__}.{name} is not a sequence of a primitive type")  # pragma: no cover
        machine.members_machines[name] = _Octets()


for _cls in (Image_, CompressedImage_, MeshFile_):
    _use_octets(_cls, "data")
