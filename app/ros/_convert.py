"""ROS 2 messages -> semmap: images, depth, CameraInfo, TF, edge detections.

Every function takes a message *object* with ROS 2 field names (a rosbags message from a bag, or an
rclpy message in the bridge: the same attributes), so the bag reader and the live bridge share them.
Depth comes out as float32 metres (engine.depth conventions: 0 = no reading); colour as 8-bit BGR.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from app.protocol import ProtocolError
from engine.camera import CameraIntrinsics
from engine.depth import decode_depth
from engine.detections import Detections
from engine.errors import SemmapError
from engine.stamps import to_ros_time
from engine.transforms import F64, pq_from_transform, transform_from_pq


class RosConversionError(SemmapError):
    """A ROS message semmap cannot turn into a frame (encoding, size, format); the message says which."""


# sensor_msgs/Image encodings -> (dtype, channels)
_IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "8UC3": ("u1", 3),
    "mono16": ("u2", 1),
    "16UC1": ("u2", 1),
    "32FC1": ("f4", 1),
}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3")


def stamp_ns(header: Any) -> int:
    """Integer nanoseconds of a ``std_msgs/Header`` (``stamp.sec``, ``stamp.nanosec``)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_array(msg: Any) -> NDArray[Any]:
    """The pixels of a ``sensor_msgs/Image`` as (H, W) or (H, W, C), honouring ``step`` and ``is_bigendian``."""
    enc = str(msg.encoding)
    if enc not in _IMAGE_ENCODINGS:
        raise RosConversionError(
            f"sensor_msgs/Image encoding {enc!r} unsupported; expected one of {list(_IMAGE_ENCODINGS)}"
        )
    kind, channels = _IMAGE_ENCODINGS[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = (
        np.asarray(msg.data, dtype=np.uint8).reshape(-1)
        if not isinstance(msg.data, bytes)
        else np.frombuffer(msg.data, np.uint8)
    )
    row = w * channels * dtype.itemsize
    if step < row or data.size < step * h:
        raise RosConversionError(
            f"sensor_msgs/Image {w}x{h} {enc}: {data.size} bytes with step {step}, need {row} per row"
        )
    rows = data[: step * h].reshape(h, step)[:, :row]
    arr = np.ascontiguousarray(rows).view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))
    return arr.astype(dtype.newbyteorder("="), copy=False)


def color_from_image(msg: Any) -> NDArray[np.uint8]:
    """BGR uint8 (H, W, 3) from a colour ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8)."""
    enc = str(msg.encoding)
    if enc not in COLOR_ENCODINGS:
        raise RosConversionError(f"colour image encoding {enc!r} unsupported; expected one of {list(COLOR_ENCODINGS)}")
    arr = image_array(msg)
    if enc in ("mono8", "8UC1"):
        return np.ascontiguousarray(cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR))
    if enc == "rgb8":
        return np.ascontiguousarray(arr[..., ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(cv2.cvtColor(arr, cv2.COLOR_RGBA2BGR))
    if enc == "bgra8":
        return np.ascontiguousarray(cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR))
    return np.ascontiguousarray(arr)


def color_from_compressed(msg: Any) -> NDArray[np.uint8]:
    """BGR uint8 from a ``sensor_msgs/CompressedImage`` (``format`` "jpeg"/"png", "rgb8; jpeg compressed bgr8", ...)."""
    img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise RosConversionError(f"CompressedImage (format {msg.format!r}, {len(msg.data)} bytes) is not a JPEG/PNG")
    return np.asarray(img, dtype=np.uint8)


# --------------------------------------------------------------------------- depth
# compressed_depth_image_transport: ``data`` = ConfigHeader (int32 format, float32 depthParam[2]) + PNG.
_CDEPTH_HEADER = struct.Struct("<iff")
CDEPTH_QUANT_Z0 = 100.0  # the plugin's default depth_quantization
CDEPTH_MAX_M = 10.0  # its default depth_max


def depth_from_image(msg: Any) -> NDArray[np.float32]:
    """Float32 metres from a depth ``sensor_msgs/Image`` (16UC1/mono16 millimetres, 32FC1 metres)."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise RosConversionError(f"depth image encoding {enc!r} unsupported; expected one of {list(DEPTH_ENCODINGS)}")
    arr = image_array(msg)
    return decode_depth(arr, "32FC1" if enc == "32FC1" else "16UC1")


def depth_from_compressed(msg: Any) -> NDArray[np.float32]:
    """Float32 metres from a ``compressedDepth`` ``sensor_msgs/CompressedImage`` (format
    ``"16UC1; compressedDepth png"`` or ``"32FC1; compressedDepth png"``: a 12-byte header, then a
    16-bit PNG of millimetres, or of quantised inverse depth for 32FC1)."""
    fmt = str(msg.format)
    if "compressedDepth" not in fmt:
        raise RosConversionError(f"CompressedImage format {fmt!r} is not compressedDepth")
    if "rvl" in fmt.lower():
        raise RosConversionError(f"compressedDepth RVL ({fmt!r}) is not supported; record with the png format")
    data = bytes(msg.data)
    if len(data) <= _CDEPTH_HEADER.size:
        raise RosConversionError(f"compressedDepth message of {len(data)} bytes has no PNG after its 12-byte header")
    _, quant_a, quant_b = _CDEPTH_HEADER.unpack_from(data)
    png = cv2.imdecode(np.frombuffer(data[_CDEPTH_HEADER.size :], np.uint8), cv2.IMREAD_UNCHANGED)
    if png is None or png.dtype != np.uint16 or png.ndim != 2:
        raise RosConversionError(f"compressedDepth ({fmt!r}): payload is not a single-channel 16-bit PNG")
    encoding = fmt.split(";")[0].strip()
    if encoding == "32FC1":
        inv = png.astype(np.float32)
        with np.errstate(divide="ignore"):
            metres = np.float32(quant_a) / (inv - np.float32(quant_b))
        metres[png == 0] = np.nan
        return decode_depth(metres.astype(np.float32), "32FC1")
    if encoding not in ("16UC1", "mono16"):
        raise RosConversionError(f"compressedDepth encoding {encoding!r} unsupported; expected 16UC1 or 32FC1")
    return decode_depth(png, "16UC1")


def compressed_depth_data(depth: NDArray[Any]) -> tuple[str, bytes]:
    """``(format, data)`` of a compressedDepth message for uint16 mm or float32 m depth (the plugin's encoder)."""
    if depth.dtype == np.uint16:
        png = depth
        header = _CDEPTH_HEADER.pack(0, 0.0, 0.0)
        fmt = "16UC1; compressedDepth png"
    else:
        quant_a = CDEPTH_QUANT_Z0 * (CDEPTH_QUANT_Z0 + 1.0)
        quant_b = 1.0 - quant_a / CDEPTH_MAX_M
        d = depth.astype(np.float32)
        ok = np.isfinite(d) & (d > 0) & (d < CDEPTH_MAX_M)
        png = np.zeros(d.shape, np.uint16)
        png[ok] = (quant_a / d[ok] + quant_b).astype(np.uint16)
        header = _CDEPTH_HEADER.pack(0, quant_a, quant_b)
        fmt = "32FC1; compressedDepth png"
    ok_png, buf = cv2.imencode(".png", png, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok_png:
        raise RosConversionError("PNG encoding failed")
    return fmt, header + buf.tobytes()


def depth_from_message(msg: Any) -> NDArray[np.float32]:
    """Depth from an Image or a compressedDepth CompressedImage."""
    return depth_from_compressed(msg) if hasattr(msg, "format") else depth_from_image(msg)


def color_from_message(msg: Any) -> NDArray[np.uint8]:
    return color_from_compressed(msg) if hasattr(msg, "format") else color_from_image(msg)


# --------------------------------------------------------------------------- camera info, TF
def intrinsics_from_camera_info(msg: Any) -> CameraIntrinsics:
    """Pinhole intrinsics of a ``sensor_msgs/CameraInfo`` (``k``, ``d``, size, distortion model)."""
    fields = {
        "width": int(msg.width),
        "height": int(msg.height),
        "k": [float(v) for v in msg.k],
        "d": [float(v) for v in msg.d],
        "distortion_model": str(msg.distortion_model),
    }
    return CameraIntrinsics.from_camera_info(fields)


@dataclass(frozen=True)
class TFSample:
    """One ``geometry_msgs/TransformStamped``: ``T_parent_child`` at ``stamp_ns``."""

    parent: str
    child: str
    stamp_ns: int
    T: F64
    static: bool


def _frame(name: str) -> str:
    return name[1:] if name.startswith("/") else name  # tf2 frame names carry no leading slash


def transform_of(translation: Any, rotation: Any) -> F64:
    """4x4 from ROS ``Vector3`` + ``Quaternion`` (x, y, z, w), normalised as the service normalises."""
    t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(t)) and 0.9 < norm < 1.1):
        raise RosConversionError(f"transform with translation {t.tolist()} and rotation {q.tolist()} is not rigid")
    return transform_from_pq(t, q / norm)


def transform_stamped(parent: str, child: str, stamp_ns: int, T: F64) -> dict[str, Any]:
    """A ``geometry_msgs/TransformStamped`` as fields (for :func:`~app.ros._types.to_ros`): ``T`` is
    ``T_parent_child`` at ``stamp_ns``. The inverse of :func:`tf_samples`' reading of one."""
    p, q = pq_from_transform(T)
    return {
        "header": {"stamp": to_ros_time(stamp_ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": {"x": p[0], "y": p[1], "z": p[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
        },
    }


def tf_samples(msg: Any, static: bool) -> list[TFSample]:
    """The transforms of a ``tf2_msgs/TFMessage`` (from ``/tf``, or ``/tf_static`` with ``static``)."""
    out = []
    for ts in msg.transforms:
        T = transform_of(ts.transform.translation, ts.transform.rotation)
        out.append(
            TFSample(_frame(str(ts.header.frame_id)), _frame(str(ts.child_frame_id)), stamp_ns(ts.header), T, static)
        )
    return out


# --------------------------------------------------------------------------- edge detections
def detections_from_json(text: str, intrinsics: CameraIntrinsics) -> tuple[int, Detections]:
    """``(stamp_ns, Detections)`` of an edge-detections ``std_msgs/String``: JSON ``{"stamp_ns": int,
    "detections": [...]}`` with each detection as in the protocol's ``frame.detections`` (class,
    score, box, rle or polygons)."""
    from app.protocol import Hello, parse_detections  # the protocol's own parser: one definition of the format

    try:
        doc = json.loads(text)
        stamp = int(doc["stamp_ns"])
        items = doc["detections"]
    except (ValueError, KeyError, TypeError) as exc:
        raise RosConversionError(f"edge detections must be JSON {{stamp_ns, detections}}: {exc}") from exc
    hello = Hello("", intrinsics, "", "", "", np.eye(4), "16UC1")
    try:
        return stamp, parse_detections(items, hello, 0)
    except ProtocolError as exc:
        raise RosConversionError(f"edge detections at {stamp}: {exc}") from exc


def detections_json(stamp: int, detections: list[dict[str, Any]]) -> str:
    """The ``std_msgs/String`` payload for :func:`detections_from_json` (``detections`` as
    :func:`app.protocol.detections_fields` makes them)."""
    return json.dumps({"stamp_ns": int(stamp), "detections": detections}, separators=(",", ":"))
