"""The rosbags typestore semmap reads and writes with: ROS 2 Humble plus ``vision_msgs``.

``vision_msgs`` is not in rosbags' stores, so its 4.x (ROS 2 Humble and later) definitions are
registered here from the ``.msg`` text. Messages are built from and turned into plain dicts with the
ROS field names (:func:`to_ros`, :func:`to_dict`), the same dicts the bridge hands to rclpy.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np

# vision_msgs 4.x (ros-perception/vision_msgs, ROS 2 branch): the field lists of the messages we export.
VISION_MSGS: dict[str, str] = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
}

_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


@functools.cache
def typestore() -> Any:
    """ROS 2 Humble's message types with ``vision_msgs`` registered (needs the ``rosbags`` package)."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as exc:  # pragma: no cover - the ros extra is missing
        raise ImportError("reading and writing ROS 2 bags needs rosbags: pip install 'semmap[ros]'") from exc
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _default(kind: str) -> Any:
    if kind == "string":
        return ""
    if kind == "bool":
        return False
    return 0.0 if kind.startswith("float") else 0


def _value(store: Any, node: tuple[Any, Any], value: Any) -> Any:
    from rosbags.interfaces import Nodetype

    kind, detail = node
    if kind == Nodetype.NAME:
        return to_ros(detail, value if value is not None else {}, store)
    if kind == Nodetype.BASE:
        base = detail[0]
        if value is None:
            return _default(base)
        if base == "string":
            return str(value)
        if base == "bool":
            return bool(value)
        return float(value) if base.startswith("float") else int(value)
    (sub_kind, sub_detail), length = detail
    if sub_kind == Nodetype.BASE and sub_detail[0] in _NUMPY:
        dtype = _NUMPY[sub_detail[0]]
        if value is None:
            return np.zeros(length if kind == Nodetype.ARRAY else 0, dtype)
        if isinstance(value, bytes | bytearray | memoryview):
            return np.frombuffer(bytes(value), dtype).copy()
        return np.asarray(value, dtype=dtype).reshape(-1)
    return [_value(store, (sub_kind, sub_detail), v) for v in (value or [])]


def to_ros(msgtype: str, fields: Mapping[str, Any], store: Any = None) -> Any:
    """A rosbags message object of ``msgtype`` (e.g. ``visualization_msgs/msg/Marker``) from a dict of ROS
    field names; missing fields take ROS defaults (0, "", empty)."""
    store = store or typestore()
    cls = store.types[msgtype]
    _, defs = store.fielddefs[msgtype]
    unknown = set(fields) - {name for name, _ in defs}
    if unknown:
        raise KeyError(f"{msgtype} has no field(s) {sorted(unknown)}")
    return cls(**{name: _value(store, node, fields.get(name)) for name, node in defs})


def to_dict(msg: Any) -> Any:
    """A plain dict (lists, floats, ints, str) of a rosbags or rclpy message, recursively."""
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, list | tuple):
        return [to_dict(v) for v in msg]
    if isinstance(msg, bytes | bytearray):
        return list(msg)
    names = getattr(msg, "__dataclass_fields__", None)
    if names is None:
        slots = getattr(msg, "get_fields_and_field_types", None)  # rclpy messages
        if slots is None:
            return msg.item() if isinstance(msg, np.generic) else msg
        names = slots()
    return {k: to_dict(getattr(msg, k)) for k in names if k != "__msgtype__" and not k.isupper()}
