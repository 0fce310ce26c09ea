"""The robot feed protocol: binary msgpack messages over the websocket ``/api/v1/robots/{robot_id}/stream``.

Every message is a msgpack map with ``type`` (str) and ``v`` (int, :data:`PROTOCOL_VERSION`). Each message
is a dataclass here whose fields, documented with their type, shape, unit and frame, are the message's
keys (:func:`wire_fields`):

robot -> server
    :class:`Hello` (``hello``), :class:`FrameMsg` (``frame``), :class:`TfMsg` (``tf``), :class:`Bye` (``bye``)
server -> robot
    :class:`Welcome` (``welcome``), :class:`Ack` (``ack``), :class:`ErrorMsg` (``error``)

``to_json()`` gives a message's map (JSON types, plus ``bytes`` for a frame's images: msgpack carries both)
and :func:`pack` packs it; ``from_json()`` reads one back from :func:`unpack`'s map, checked. The server
reads a frame in two steps: :class:`IncomingFrame` on receipt (sequence number and TF, on the event loop),
then :meth:`IncomingFrame.decode` into a :class:`Frame` (images, pose, detections; on the robot's worker
thread).

Units: metres, radians, nanoseconds since the epoch (ROS stamps); transforms are ``translation``
``[x, y, z]`` plus ``rotation`` ``[x, y, z, w]`` (ROS quaternion order), parent <- child. The same field
list for readers, with the connection rules, is ``docs/protocol.md``; ``tests/app/test_protocol_doc.py``
fails when the page and these classes disagree.

The server closes the connection only for protocol violations: a text message (1003), a message
larger than the size limit (1009, refused before it is read), a bad or missing API key (4401 / 4403).
"""

from __future__ import annotations

import enum
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, Protocol, TypedDict, TypeGuard

import cv2
import msgpack
import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.classes import CLASSES
from engine.depth import decode_depth
from engine.detections import Detections
from engine.errors import SemmapError
from engine.masks import polygon_mask, rle_decode, rle_encode
from engine.transforms import pq_from_transform, transform_from_pq

PROTOCOL_VERSION = 1
"""The version every message carries as ``v``; the server refuses any other."""
MAX_INT64 = 2**63
MAX_SEQ = 2**53
"""Frame sequence numbers are below this: exact in JSON (the REST API, the dashboard) and far beyond any patrol."""
DEPTH_FORMATS = ("png16", "raw", "raw+zstd", "raw+lz4")
COLOR_FORMATS = ("jpeg", "png")
DEPTH_ENCODINGS = ("16UC1", "32FC1")

CLOSE_UNSUPPORTED = 1003
CLOSE_TOO_BIG = 1009
CLOSE_UNAUTHORIZED = 4401
CLOSE_FORBIDDEN = 4403
CLOSE_REDIRECT = 4307
"""Several replicas: another server owns the map the hello names; the close reason is its URL
(``http(s)://HOST:PORT``). The robot says hello there (:class:`app.client.RobotClient` follows it)."""
CLOSE_MOVED = 4409
"""Several replicas: this server lost the map's lease to another (it was paused or cut off past the lease).
Frames not acked were not mapped: the robot reconnects (to any replica, which sends it to the owner) and
sends them again."""


@dataclass(frozen=True)
class Close:
    """Not a message: the server closes the robot's connection with ``code`` and ``reason``."""

    code: int
    reason: str


LEASE_LOST = Close(CLOSE_MOVED, "this server lost the map's lease: reconnect")
"""How a replica that lost a map's lease closes its robots' connections."""


class ProtocolError(SemmapError):
    """A message the server cannot use. ``code`` is machine-readable; the message says what to fix."""

    def __init__(self, code: str, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.seq = seq


@dataclass(frozen=True)
class Limits:
    """What one robot's messages may make the server decode: refused beyond these, before the work."""

    max_detections: int = 256
    """edge detections per frame"""
    max_mask_megapixels: float = 100.0
    """decoded edge-detection masks per frame: detections x width x height, in millions of pixels"""
    max_width: int = 4096
    """camera image width (hello.camera_info)"""
    max_height: int = 4096
    """camera image height (hello.camera_info)"""


DEFAULT_LIMITS = Limits()


# ------------------------------------------------------------------ wire values inside messages
class Blob(TypedDict):
    """An encoded image: ``format`` names the encoding, ``data`` holds its bytes."""

    format: str
    data: bytes


class TransformJSON(TypedDict):
    """A rigid transform: ``translation`` [x, y, z] metres, ``rotation`` [x, y, z, w] unit quaternion."""

    translation: list[float]
    rotation: list[float]


class TFEdgeJSON(TypedDict):
    """A TF edge on the wire: the transform parent <- child at ``stamp_ns``."""

    parent: str
    child: str
    stamp_ns: int
    translation: list[float]
    rotation: list[float]


EdgeDetection = TypedDict(
    "EdgeDetection",
    {"class": str, "score": float, "box": list[float], "rle": list[int], "polygons": list[list[list[float]]]},
    total=False,
)
"""One robot-side detection in ``frame.detections``: ``class``, ``score`` in [0, 1], ``box`` [x0, y0, x1, y1]
pixels, and its mask as ``rle`` (row-major runs starting with background, covering the image exactly; see
:mod:`engine.masks`) or ``polygons`` ([[[x, y], ...], ...] pixels)."""

AckDetection = TypedDict("AckDetection", {"class": str, "score": float, "box": list[float]})
"""A detection the server registered for a frame: ``class``, ``score`` (4 decimals), ``box`` [x0, y0, x1, y1] pixels."""

AckEvent = TypedDict("AckEvent", {"kind": str, "id": int | None, "class": str, "reason": str})
"""A landmark change a frame caused: ``kind`` (created, updated, retired), ``id`` (the landmark's id in the
REST API), ``class``, ``reason``."""


def wire_fields(message_class: type) -> tuple[str, ...]:
    """A message class's keys on the wire besides ``type`` and ``v``, in field order: a field's own name, or
    the key its metadata names as ``wire`` (None: a field that is not sent)."""
    keys = (f.metadata.get("wire", f.name) for f in fields(message_class))
    return tuple(k for k in keys if k is not None)


def _header(kind: str) -> dict[str, Any]:
    return {"type": kind, "v": PROTOCOL_VERSION}


class Message(Protocol):
    """What :func:`pack` takes besides a plain map: any message dataclass of this module."""

    def to_json(self) -> Mapping[str, Any]: ...


# ------------------------------------------------------------------ helpers
def pack(message: Mapping[str, Any] | Message) -> bytes:
    """The msgpack bytes of a message (a dataclass of this module, or its map)."""
    data = message if isinstance(message, Mapping) else message.to_json()
    out: bytes = msgpack.packb(dict(data), use_bin_type=True)
    return out


def unpack(data: bytes) -> dict[str, Any]:
    """A message's map, or a ProtocolError saying why the bytes are not one."""
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except msgpack.ExtraData as exc:
        raise ProtocolError(
            "bad_msgpack", f"message has {len(exc.extra)} trailing bytes after the msgpack map"
        ) from exc
    except (ValueError, msgpack.UnpackException) as exc:
        raise ProtocolError("bad_msgpack", f"message is not valid msgpack ({len(data)} bytes): {exc}") from exc
    if not isinstance(msg, dict):
        raise ProtocolError("bad_message", f"message must be a msgpack map, got {type(msg).__name__}")
    kind = msg.get("type")
    if not isinstance(kind, str):
        raise ProtocolError("bad_message", "message has no 'type' string")
    version = msg.get("v")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            "unsupported_version",
            f"protocol version {version!r} is not supported; this server speaks version {PROTOCOL_VERSION}",
            seq_of(msg),
        )
    return msg


def _is_int(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def seq_of(msg: Mapping[str, Any]) -> int | None:
    """The message's ``seq`` if it is an integer (not yet range-checked)."""
    seq = msg.get("seq")
    return seq if _is_int(seq) else None


def frame_seq(msg: Mapping[str, Any]) -> int:
    """A ``frame``'s sequence number, checked to be an integer in [0, 2^53) (a ProtocolError ``bad_frame``
    otherwise, carrying the number when it is an integer out of range)."""
    seq = msg.get("seq")
    if not _is_int(seq) or not 0 <= seq < MAX_SEQ:
        raise ProtocolError("bad_frame", f"frame.seq must be an integer in [0, 2^53), got {seq!r}", seq_of(msg))
    return int(seq)


def _transform(item: Any, what: str) -> NDArray[np.float64]:
    if not isinstance(item, Mapping):
        raise ProtocolError("bad_transform", f"{what}: expected {{translation, rotation}}, got {type(item).__name__}")
    try:
        t = np.asarray(item["translation"], dtype=np.float64).reshape(3)
        q = np.asarray(item["rotation"], dtype=np.float64).reshape(4)
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError("bad_transform", f"{what}: needs translation [x,y,z] and rotation [x,y,z,w]") from exc
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise ProtocolError("bad_transform", f"{what}: NaN or Inf in translation {t.tolist()} / rotation {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if not 0.9 < norm < 1.1:
        raise ProtocolError("bad_transform", f"{what}: rotation quaternion has norm {norm:.3f}, expected 1")
    return transform_from_pq(t, q / norm)


def transform_fields(T: NDArray[np.float64]) -> TransformJSON:
    """``{translation, rotation}`` of a 4x4 transform (quaternion x, y, z, w)."""
    p, q = pq_from_transform(T)
    return {"translation": [float(v) for v in p], "rotation": [float(v) for v in q]}


def _is_json(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        return False
    return True


# ------------------------------------------------------------------ robot -> server
@dataclass(frozen=True)
class Hello:
    """``hello``: the first message of a connection, sent again after a reconnect. It names the map and
    describes the camera and the TF frames that give its pose."""

    TYPE: ClassVar[str] = "hello"

    map_name: str = field(metadata={"wire": "map"})
    """str: the name of the map (a floor) being mapped; surrounding spaces are dropped"""
    intrinsics: CameraIntrinsics = field(metadata={"wire": "camera_info"})
    """the camera. On the wire ``camera_info``, a map of sensor_msgs/CameraInfo fields: ``width``, ``height``
    (pixels, at most :class:`Limits` ``max_width`` x ``max_height``), ``k`` (9 floats, row-major 3x3, pixels),
    ``d`` (distortion coefficients), ``distortion_model`` ("plumb_bob" or "rational_polynomial"; "" when
    ``d`` is all zero)"""
    camera_frame: str
    """str: the optical frame of the images (z forward, x right, y down)"""
    base_frame: str
    """str: the robot frame that TF links to ``fixed_frame`` (default "base_link")"""
    fixed_frame: str
    """str: the map's frame, in which landmarks are placed (default "map")"""
    T_base_camera: NDArray[np.float64]
    """(4, 4) float64, metres: the static TF base_frame <- camera_frame; on the wire ``{translation, rotation}``"""
    depth_encoding: str
    """"16UC1" (uint16 millimetres) or "32FC1" (float32 metres): how the frames' depth images are stored"""
    client: str = ""
    """str, optional: free text, the name and version of the client"""
    session_id: int | None = None
    """int in [1, 2^63), optional: continue this session (the ``session_id`` of an earlier ``welcome``; a
    reconnecting client sends it). Without it the robot's open session on this map is ended and a new one
    starts, so a restarted robot that numbers its frames from 0 again is mapped, not ignored as duplicates."""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False, metadata={"wire": None})
    """Not sent: the hello as received, JSON-safe (the session row keeps it)."""

    def to_json(self) -> dict[str, Any]:
        msg = {
            **_header(self.TYPE),
            "map": self.map_name,
            "camera_info": self.intrinsics.to_camera_info(),
            "camera_frame": self.camera_frame,
            "base_frame": self.base_frame,
            "fixed_frame": self.fixed_frame,
            "T_base_camera": transform_fields(self.T_base_camera),
            "depth_encoding": self.depth_encoding,
            "client": self.client,
        }
        if self.session_id is not None:
            msg["session_id"] = self.session_id
        return msg

    @classmethod
    def from_json(cls, msg: Mapping[str, Any], limits: Limits = DEFAULT_LIMITS) -> Hello:
        """The checked hello; a ProtocolError (``hello_required``, ``bad_hello``, ``bad_camera_info``,
        ``bad_transform``) says what is wrong."""
        if msg.get("type") != cls.TYPE:
            raise ProtocolError("hello_required", f"the first message must be 'hello', got {msg.get('type')!r}")
        name = msg.get("map")
        if not isinstance(name, str) or not name.strip():
            raise ProtocolError("bad_hello", "hello.map must name the map being mapped")
        info = msg.get("camera_info")
        if not isinstance(info, Mapping):
            raise ProtocolError("bad_hello", "hello.camera_info must be a map of sensor_msgs/CameraInfo fields")
        if not all(isinstance(key, str) for key in info):
            raise ProtocolError("bad_camera_info", "hello.camera_info: field names must be strings")
        try:
            K = CameraIntrinsics.from_camera_info(info)
        except (SemmapError, OverflowError) as exc:  # OverflowError: an infinite width or height
            raise ProtocolError("bad_camera_info", f"hello.camera_info: {exc}") from exc
        if K.width > limits.max_width or K.height > limits.max_height:
            raise ProtocolError(
                "bad_camera_info",
                f"hello.camera_info: a {K.width}x{K.height} image is larger than this server takes "
                f"({limits.max_width}x{limits.max_height}, SEMMAP_MAX_CAMERA_WIDTH / SEMMAP_MAX_CAMERA_HEIGHT)",
            )
        enc = msg.get("depth_encoding")
        if enc not in DEPTH_ENCODINGS:
            raise ProtocolError("bad_hello", f"hello.depth_encoding must be '16UC1' or '32FC1', got {enc!r}")
        frames = {}
        for key, default in (("camera_frame", None), ("base_frame", "base_link"), ("fixed_frame", "map")):
            value = msg.get(key, default)
            if not isinstance(value, str) or not value:
                raise ProtocolError("bad_hello", f"hello.{key} must be a frame name, got {value!r}")
            frames[key] = value
        T = _transform(msg.get("T_base_camera"), "hello.T_base_camera")
        session_id = msg.get("session_id")
        if session_id is not None and (not _is_int(session_id) or not 1 <= session_id < MAX_INT64):
            raise ProtocolError("bad_hello", f"hello.session_id must be an integer in [1, 2^63), got {session_id!r}")
        # The session keeps the hello as JSON: fields JSON cannot hold (bytes, NaN, a non-string key) are left out.
        raw = {
            k: v
            for k, v in msg.items()
            if isinstance(k, str)
            and k != "camera_info"
            and isinstance(v, str | int | float | list | dict)
            and _is_json(v)
        }
        raw["camera_info"] = K.to_camera_info()
        return cls(
            name.strip(),
            K,
            frames["camera_frame"],
            frames["base_frame"],
            frames["fixed_frame"],
            T,
            str(enc),
            str(msg.get("client", "")),
            session_id,
            raw,
        )


def parse_hello(msg: Mapping[str, Any], limits: Limits = DEFAULT_LIMITS) -> Hello:
    """:meth:`Hello.from_json`."""
    return Hello.from_json(msg, limits)


def hello_message(
    map_name: str,
    intrinsics: CameraIntrinsics,
    T_base_camera: NDArray[np.float64],
    camera_frame: str = "camera_optical",
    base_frame: str = "base_link",
    fixed_frame: str = "map",
    depth_encoding: str = "16UC1",
    client: str = "semmap-client",
) -> dict[str, Any]:
    """A ``hello``'s map, with the usual frame names as defaults."""
    hello = Hello(map_name, intrinsics, camera_frame, base_frame, fixed_frame, T_base_camera, depth_encoding, client)
    return hello.to_json()


@dataclass(frozen=True, eq=False)
class TFEdge:
    """One TF edge: the transform parent <- child at a stamp."""

    parent: str
    """the parent frame"""
    child: str
    """the child frame"""
    stamp_ns: int
    """nanoseconds since the epoch, in [0, 2^63)"""
    T: NDArray[np.float64]
    """(4, 4) float64, metres: T_parent_child; on the wire ``translation`` and ``rotation``"""

    def to_json(self) -> TFEdgeJSON:
        p, q = pq_from_transform(self.T)
        return {
            "parent": self.parent,
            "child": self.child,
            "stamp_ns": int(self.stamp_ns),
            "translation": [float(v) for v in p],
            "rotation": [float(v) for v in q],
        }


def parse_tf_edges(items: Any, seq: int | None = None) -> list[TFEdge]:
    """A list of TF edges (a frame's ``tf``, a ``tf`` message's ``edges``; None: no edges), checked; a
    ProtocolError ``bad_tf`` / ``bad_transform`` (with the frame's ``seq``) says which edge is wrong."""
    if items is None:
        return []
    if not isinstance(items, list):
        raise ProtocolError("bad_tf", "tf must be a list of edges", seq)
    edges = []
    for i, e in enumerate(items):
        if not isinstance(e, Mapping) or not isinstance(e.get("parent"), str) or not isinstance(e.get("child"), str):
            raise ProtocolError("bad_tf", f"tf[{i}] needs parent and child frame names", seq)
        stamp = e.get("stamp_ns")
        if not _is_int(stamp) or not 0 <= stamp < MAX_INT64:
            raise ProtocolError("bad_tf", f"tf[{i}].stamp_ns must be an integer in [0, 2^63) (nanoseconds)", seq)
        try:
            T = _transform(e, f"tf[{i}] {e['parent']}<-{e['child']}")
        except ProtocolError as exc:
            raise ProtocolError(exc.code, str(exc), seq) from exc
        edges.append(TFEdge(e["parent"], e["child"], stamp, T))
    return edges


def tf_fields(parent: str, child: str, stamp_ns: int, T: NDArray[np.float64]) -> TFEdgeJSON:
    """A TF edge's wire form (:meth:`TFEdge.to_json`)."""
    return TFEdge(parent, child, stamp_ns, T).to_json()


@dataclass(frozen=True, eq=False)
class FrameMsg:
    """``frame``: one depth image (and optionally its colour image), with its pose or the TF to find it,
    and optionally the robot's own detections. The values are in their wire form, encoded
    (:func:`encode_depth_blob`, :func:`encode_color_blob`, :func:`tf_fields`, :func:`detections_fields`);
    the server reads a frame with :class:`IncomingFrame`."""

    TYPE: ClassVar[str] = "frame"

    seq: int
    """int in [0, 2^53): strictly increasing over a robot's session (reconnects included)"""
    stamp_ns: int
    """int, nanoseconds since the epoch: the image stamp"""
    depth: Blob
    """``{format, data}``: format "png16" (16-bit PNG, 16UC1 only), "raw" (little-endian rows of the hello's
    ``depth_encoding``), "raw+zstd" or "raw+lz4" (raw, compressed as one zstd / lz4 frame); (height, width) as
    in ``camera_info``"""
    color: Blob | None = None
    """``{format, data}``, optional: "jpeg" or "png", 8-bit, in the channel order OpenCV encodes (decoded as
    BGR), the depth image's size. Required when the server runs the detector."""
    tf: list[TFEdgeJSON] = field(default_factory=list)
    """TF edges ``{parent, child, stamp_ns, translation, rotation}``, optional: the dynamic transforms
    published since the previous frame (the server looks the pose up at the image stamp, interpolating)"""
    T_map_camera: NDArray[np.float64] | None = None
    """(4, 4) float64, metres, optional: the pose T_fixed_camera directly, instead of ``tf``; on the wire
    16 floats, row-major"""
    detections: list[EdgeDetection] | None = None
    """optional, robot-side inference (:data:`EdgeDetection`): at most :class:`Limits` ``max_detections``
    per frame, whose masks decode to at most ``max_mask_megapixels``"""

    def to_json(self) -> dict[str, Any]:
        msg: dict[str, Any] = {**_header(self.TYPE), "seq": int(self.seq), "stamp_ns": int(self.stamp_ns)}
        msg["depth"] = self.depth
        if self.color is not None:
            msg["color"] = self.color
        if self.tf:
            msg["tf"] = self.tf
        if self.T_map_camera is not None:
            msg["T_map_camera"] = [float(v) for v in np.asarray(self.T_map_camera, dtype=np.float64).reshape(-1)]
        if self.detections is not None:
            msg["detections"] = self.detections
        return msg


def frame_message(
    seq: int,
    stamp_ns: int,
    depth: Blob,
    color: Blob | None = None,
    tf: list[TFEdgeJSON] | None = None,
    T_map_camera: NDArray[np.float64] | None = None,
    detections: list[EdgeDetection] | None = None,
) -> dict[str, Any]:
    """A ``frame``'s map (:class:`FrameMsg`)."""
    return FrameMsg(seq, stamp_ns, depth, color, tf or [], T_map_camera, detections).to_json()


@dataclass(frozen=True, eq=False)
class TfMsg:
    """``tf``: TF edges between frames (e.g. 100 Hz odometry), added to the robot's buffer all or none."""

    TYPE: ClassVar[str] = "tf"

    edges: list[TFEdge]
    """the edges; on the wire each ``{parent, child, stamp_ns, translation, rotation}``"""

    def to_json(self) -> dict[str, Any]:
        return {**_header(self.TYPE), "edges": [e.to_json() for e in self.edges]}

    @classmethod
    def from_json(cls, msg: Mapping[str, Any]) -> TfMsg:
        return cls(parse_tf_edges(msg.get("edges")))


@dataclass(frozen=True)
class Bye:
    """``bye``: the patrol is over; the server ends the session and closes the connection."""

    TYPE: ClassVar[str] = "bye"

    def to_json(self) -> dict[str, Any]:
        return _header(self.TYPE)


ROBOT_MESSAGES: dict[str, type] = {"hello": Hello, "frame": FrameMsg, "tf": TfMsg, "bye": Bye}
"""The messages a robot sends, by ``type``."""


# ------------------------------------------------------------------ reading a frame (server side)
@dataclass(frozen=True, eq=False)
class Frame:
    """A decoded ``frame``: what the mapping pipeline takes."""

    seq: int
    """the frame's sequence number"""
    stamp_ns: int
    """the image stamp, nanoseconds since the epoch"""
    depth_m: NDArray[np.float32]
    """(H, W) float32 metres along the optical axis; 0 where there is no reading"""
    color: NDArray[np.uint8] | None
    """(H, W, 3) uint8 BGR, or None without a colour image"""
    T_map_camera: NDArray[np.float64] | None
    """(4, 4) float64, metres: T_fixed_camera when the frame gave its pose; None: look it up in TF"""
    detections: Detections | None
    """the robot's own detections at the camera's size, or None (the server's detector runs)"""


@dataclass(frozen=True, eq=False)
class IncomingFrame:
    """A ``frame`` as the server receives it. ``seq`` and ``tf`` are read on receipt, on the event loop:
    they are cheap, the sequence number decides whether the frame is queued at all, and the TF must reach
    the robot's buffer even when the frame is later dropped from the queue. The rest stays in its wire
    form until :meth:`decode` (CPU work, on the robot's worker thread)."""

    seq: int
    """the checked sequence number (:func:`frame_seq`)"""
    tf: list[TFEdge]
    """the frame's checked TF edges"""
    msg: Mapping[str, Any]
    """the message's map"""

    @classmethod
    def from_json(cls, msg: Mapping[str, Any]) -> IncomingFrame:
        seq = frame_seq(msg)
        return cls(seq, parse_tf_edges(msg.get("tf"), seq), msg)

    def decode(self, hello: Hello, limits: Limits = DEFAULT_LIMITS) -> Frame:
        """Check and decode the images, the pose and the detections (a ProtocolError with this frame's
        ``seq`` says what is wrong)."""
        msg, seq = self.msg, self.seq
        stamp = msg.get("stamp_ns")
        if not _is_int(stamp) or not 0 <= stamp < MAX_INT64:
            raise ProtocolError("bad_frame", f"frame.stamp_ns must be a non-negative integer, got {stamp!r}", seq)
        depth_blob = _blob(msg, "depth", DEPTH_FORMATS, seq)
        if depth_blob is None:
            raise ProtocolError("bad_depth", "frame.depth is required", seq)
        depth = decode_depth_blob(*depth_blob, hello, seq)
        color = None
        color_blob = _blob(msg, "color", COLOR_FORMATS, seq)
        if color_blob is not None:
            _check_image_size(color_blob[1], depth.shape[1], depth.shape[0], "colour", seq)
            img = cv2.imdecode(np.frombuffer(color_blob[1], np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise ProtocolError(
                    "bad_color", f"frame.color ({color_blob[0]}, {len(color_blob[1])} bytes) is corrupt", seq
                )
            if img.shape[:2] != depth.shape:
                raise ProtocolError(
                    "bad_color",
                    f"colour is {img.shape[1]}x{img.shape[0]}, depth is {depth.shape[1]}x{depth.shape[0]}",
                    seq,
                )
            color = img
        T = None
        if msg.get("T_map_camera") is not None:
            try:
                T = np.asarray(msg["T_map_camera"], dtype=np.float64).reshape(4, 4)
            except (TypeError, ValueError) as exc:
                raise ProtocolError("bad_pose", "frame.T_map_camera must be 16 numbers (row-major 4x4)", seq) from exc
            if not np.all(np.isfinite(T)):
                raise ProtocolError("bad_pose", "frame.T_map_camera contains NaN or Inf", seq)
            R = T[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or not np.allclose(T[3], [0, 0, 0, 1]):
                raise ProtocolError("bad_pose", "frame.T_map_camera is not a rigid transform", seq)
        items = msg.get("detections")
        dets = parse_detections(items, hello, seq, limits) if items is not None else None
        return Frame(seq, int(stamp), depth, color, T, dets)


def decode_frame(msg: Mapping[str, Any], hello: Hello, limits: Limits = DEFAULT_LIMITS) -> Frame:
    """Check and decode a whole ``frame`` message, sequence number and TF included (CPU work: call it
    off the event loop). The TF edges are checked, not returned: :func:`parse_tf_edges` gives them."""
    return IncomingFrame.from_json(msg).decode(hello, limits)


def _blob(msg: Mapping[str, Any], key: str, formats: Sequence[str], seq: int) -> tuple[str, bytes] | None:
    item = msg.get(key)
    if item is None:
        return None
    if not isinstance(item, Mapping) or not isinstance(item.get("data"), bytes):
        raise ProtocolError(f"bad_{key}", f"frame.{key} must be {{format, data: bytes}}", seq)
    fmt = item.get("format")
    if fmt not in formats:
        raise ProtocolError(f"bad_{key}", f"frame.{key}.format {fmt!r} unknown; expected one of {list(formats)}", seq)
    return str(fmt), bytes(item["data"])


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's or JPEG's header, without decoding it; None if not found."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = int.from_bytes(data[i + 2 : i + 4], "big")
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
            i += 2 + length
    return None


def _check_image_size(data: bytes, width: int, height: int, what: str, seq: int) -> None:
    """Refuse an image whose header declares another size, or has no PNG or JPEG header that says,
    before decoding it (no pixel bombs: OpenCV would decode any format it knows, at any size)."""
    size = image_size(data)
    code = f"bad_{'color' if what == 'colour' else what}"
    if size is None:
        why = "no PNG or JPEG header gives its size"
        raise ProtocolError(code, f"{what} image ({len(data)} bytes) is corrupt: {why}", seq)
    if size != (width, height):
        raise ProtocolError(code, f"{what} image is {size[0]}x{size[1]}, camera_info says {width}x{height}", seq)


def decode_depth_blob(fmt: str, data: bytes, hello: Hello, seq: int) -> NDArray[np.float32]:
    K = hello.intrinsics
    dtype = np.dtype("<u2") if hello.depth_encoding == "16UC1" else np.dtype("<f4")
    expected = K.width * K.height * dtype.itemsize
    try:
        if fmt == "png16":
            if hello.depth_encoding != "16UC1":
                raise ProtocolError("bad_depth", "png16 depth needs depth_encoding 16UC1", seq)
            _check_image_size(data, K.width, K.height, "depth", seq)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None or img.dtype != np.uint16 or img.ndim != 2:
                raise ProtocolError("bad_depth", "depth is not a decodable single-channel 16-bit PNG", seq)
            arr = img
        else:
            # Decompress at most one byte more than the image needs: a small message must not be able
            # to expand into gigabytes (a decompression bomb).
            if fmt == "raw+zstd":
                import zstandard

                reader = zstandard.ZstdDecompressor().stream_reader(data)
                data = reader.read(expected + 1)
            elif fmt == "raw+lz4":
                import lz4.frame

                data = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=expected + 1)
            if len(data) != expected:
                raise ProtocolError(
                    "bad_depth",
                    f"raw depth has {len(data)} bytes; {K.width}x{K.height} {hello.depth_encoding} needs {expected}",
                    seq,
                )
            arr = np.frombuffer(data, dtype).reshape(K.height, K.width)
    except ProtocolError:
        raise
    except Exception as exc:  # zstd/lz4 raise their own error types for corrupt input
        raise ProtocolError("bad_depth", f"depth ({fmt}) cannot be decoded: {exc}", seq) from exc
    if arr.shape != (K.height, K.width):
        raise ProtocolError(
            "bad_depth", f"depth is {arr.shape[1]}x{arr.shape[0]}, camera_info says {K.width}x{K.height}", seq
        )
    return decode_depth(arr, hello.depth_encoding)


def parse_detections(items: Any, hello: Hello, seq: int, limits: Limits = DEFAULT_LIMITS) -> Detections:
    """Edge detections (the ``frame.detections`` list) as engine Detections at the camera's size.

    The number of detections and the pixels their masks decode to are checked against ``limits``
    before any mask is decoded, and the masks are decoded into one array of exactly that size."""
    K = hello.intrinsics
    if not isinstance(items, list):
        raise ProtocolError("bad_detections", "frame.detections must be a list", seq)
    n = len(items)
    if n > limits.max_detections:
        raise ProtocolError(
            "too_many_detections",
            f"frame has {n} detections; this server takes at most {limits.max_detections} per frame "
            "(SEMMAP_MAX_DETECTIONS)",
            seq,
        )
    pixels = n * K.width * K.height
    if pixels > limits.max_mask_megapixels * 1e6:
        raise ProtocolError(
            "too_many_detections",
            f"frame has {n} detections of {K.width}x{K.height}: {pixels / 1e6:.3g} million mask pixels; this server "
            f"decodes at most {limits.max_mask_megapixels:g} million per frame (SEMMAP_MAX_MASK_MEGAPIXELS)",
            seq,
        )
    if not n:
        return Detections.empty(K.height, K.width)
    names, scores = [], []
    masks = np.empty((n, K.height, K.width), bool)
    for i, d in enumerate(items):
        if not isinstance(d, Mapping):
            raise ProtocolError("bad_detections", f"detections[{i}] must be a map", seq)
        name, score = d.get("class"), d.get("score")
        if name not in CLASSES:
            raise ProtocolError(
                "bad_detections", f"detections[{i}].class {name!r} unknown; known: {', '.join(CLASSES)}", seq
            )
        if not isinstance(score, int | float) or not (0.0 <= float(score) <= 1.0):
            raise ProtocolError("bad_detections", f"detections[{i}].score must be in [0, 1], got {score!r}", seq)
        try:
            if "rle" in d:
                masks[i] = rle_decode(d["rle"], K.height, K.width)
            elif "polygons" in d:
                masks[i] = polygon_mask(d["polygons"], K.height, K.width)
            else:
                raise ProtocolError("bad_detections", f"detections[{i}] needs 'rle' or 'polygons'", seq)
        except SemmapError as exc:
            raise ProtocolError("bad_detections", f"detections[{i}]: {exc}", seq) from exc
        except (TypeError, ValueError, OverflowError) as exc:
            raise ProtocolError("bad_detections", f"detections[{i}]: malformed mask: {exc}", seq) from exc
        names.append(str(name))
        scores.append(float(score))
    return Detections.from_masks(names, np.asarray(scores, np.float32), masks)


def encode_depth_blob(depth: NDArray[Any], fmt: str = "png16", level: int = 1) -> Blob:
    """``{format, data}`` of a uint16 (mm) or float32 (m) depth image."""
    arr = np.ascontiguousarray(depth)
    if fmt == "png16":
        if arr.dtype != np.uint16:
            raise ValueError("png16 needs uint16 millimetre depth")
        ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, level])
        if not ok:
            raise ValueError("PNG encoding failed")
        return {"format": fmt, "data": buf.tobytes()}
    raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
    if fmt == "raw":
        return {"format": fmt, "data": raw}
    if fmt == "raw+zstd":
        import zstandard

        return {"format": fmt, "data": zstandard.ZstdCompressor(level=level).compress(raw)}
    if fmt == "raw+lz4":
        import lz4.frame

        return {"format": fmt, "data": lz4.frame.compress(raw)}
    raise ValueError(f"unknown depth format {fmt!r}; expected one of {DEPTH_FORMATS}")


def encode_color_blob(bgr: NDArray[np.uint8], fmt: str = "jpeg", quality: int = 85) -> Blob:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr, params)
    if not ok:
        raise ValueError(f"{fmt} encoding failed")
    return {"format": fmt, "data": buf.tobytes()}


def detections_fields(det: Detections) -> list[EdgeDetection]:
    """Edge-inference detections for a ``frame`` message (masks as RLE)."""
    return [
        {
            "class": det.class_names[i],
            "score": float(det.scores[i]),
            "box": [float(v) for v in det.xyxy[i]],
            "rle": rle_encode(det.masks[i]),
        }
        for i in range(len(det))
    ]


# ------------------------------------------------------------------ server -> robot
def _reply_field(msg: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    value = msg.get(key)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ProtocolError("bad_message", f"{msg.get('type')}.{key} is {value!r}; expected {kind}")
    return value


@dataclass(frozen=True)
class Welcome:
    """``welcome``: the answer to a ``hello``; the robot streams its frames from ``last_seq + 1`` on."""

    TYPE: ClassVar[str] = "welcome"

    session_id: int
    """the mapping session (name it in the next ``hello`` to continue it after a reconnect)"""
    map_id: int
    """the map's id in the REST API"""
    last_seq: int
    """the highest sequence number mapped in this session, -1 for a new one: continue after it (rejected
    and dropped frames do not count)"""
    resumed: bool
    """whether the hello's ``session_id`` was open and is continued"""
    queue_frames: int
    """how many frames the server queues for this robot before it drops the oldest"""
    detector: str
    """"edge" (the robot sends detections) or the server's model name"""

    def to_json(self) -> dict[str, Any]:
        return {
            **_header(self.TYPE),
            "session_id": self.session_id,
            "map_id": self.map_id,
            "last_seq": self.last_seq,
            "resumed": self.resumed,
            "queue_frames": self.queue_frames,
            "detector": self.detector,
        }

    @classmethod
    def from_json(cls, msg: Mapping[str, Any]) -> Welcome:
        return cls(
            _reply_field(msg, "session_id", int),
            _reply_field(msg, "map_id", int),
            _reply_field(msg, "last_seq", int),
            bool(msg.get("resumed", False)),
            int(msg.get("queue_frames", 0)),
            str(msg.get("detector", "")),
        )


class AckStatus(enum.StrEnum):
    """What became of a frame."""

    ACCEPTED = "accepted"
    """mapped"""
    DROPPED = "dropped"
    """the robot's queue was full: a newer frame replaced it"""
    REJECTED = "rejected"
    """refused (``reason``: the error code; an ``error`` with the frame's ``seq`` says why)"""
    DUPLICATE = "duplicate"
    """its seq is not above the last mapped frame's or a still queued one's"""


@dataclass(frozen=True)
class Ack:
    """``ack``: one per frame, saying what became of it. A mapped frame's ack also says what it found."""

    TYPE: ClassVar[str] = "ack"

    seq: int
    """the frame's sequence number"""
    status: AckStatus
    """"accepted", "dropped", "rejected" or "duplicate" (:class:`AckStatus`)"""
    reason: str = ""
    """why it was not accepted ("queue_full", an error code, "seq <= N"); "" when accepted"""
    detections: list[AckDetection] | None = None
    """accepted only: the detections registered (:data:`AckDetection`)"""
    observations: int | None = None
    """accepted only: how many detections became map-frame observations"""
    rejections: dict[str, int] | None = None
    """accepted only: ``{reason: count}`` of the detections not turned into observations"""
    events: list[AckEvent] | None = None
    """accepted only: the landmark changes the frame caused (:data:`AckEvent`)"""
    latency_ms: float | None = None
    """milliseconds from receipt to ack, server time (frames the robot's worker handled: accepted, and
    rejected once queued)"""

    @classmethod
    def accepted(
        cls,
        seq: int,
        detections: Detections,
        observations: int,
        rejections: Iterable[str],
        events: Iterable[Mapping[str, Any]],
    ) -> Ack:
        """A mapped frame's ack: its ``detections``, the number of ``observations`` they gave, the reason of
        each detection rejected, and its landmark ``events`` (as :func:`app.events.event_json` makes them)."""
        counts: dict[str, int] = {}
        for reason in rejections:
            counts[reason] = counts.get(reason, 0) + 1
        return cls(
            seq,
            AckStatus.ACCEPTED,
            "",
            [
                {
                    "class": detections.class_names[i],
                    "score": round(float(detections.scores[i]), 4),
                    "box": detections.xyxy[i].tolist(),
                }
                for i in range(len(detections))
            ],
            observations,
            counts,
            [{"kind": e["kind"], "id": e["id"], "class": e["class"], "reason": e["reason"]} for e in events],
        )

    @classmethod
    def duplicate(cls, seq: int, why: str) -> Ack:
        return cls(seq, AckStatus.DUPLICATE, why)

    @classmethod
    def dropped(cls, seq: int) -> Ack:
        return cls(seq, AckStatus.DROPPED, "queue_full")

    @classmethod
    def rejected(cls, seq: int, code: str) -> Ack:
        return cls(seq, AckStatus.REJECTED, code)

    def timed(self, latency_ms: float) -> Ack:
        """This ack with its latency."""
        return replace(self, latency_ms=latency_ms)

    def to_json(self) -> dict[str, Any]:
        msg: dict[str, Any] = {
            **_header(self.TYPE),
            "seq": self.seq,
            "status": self.status.value,
            "reason": self.reason,
        }
        for key in ("detections", "observations", "rejections", "events", "latency_ms"):
            value = getattr(self, key)
            if value is not None:
                msg[key] = value
        return msg

    @classmethod
    def from_json(cls, msg: Mapping[str, Any]) -> Ack:
        seq = _reply_field(msg, "seq", int)
        try:
            status = AckStatus(str(msg.get("status")))
        except ValueError:
            raise ProtocolError(
                "bad_message",
                f"ack.status {msg.get('status')!r} unknown; expected one of {[s.value for s in AckStatus]}",
            ) from None
        latency = msg.get("latency_ms")
        return cls(
            seq,
            status,
            str(msg.get("reason") or ""),
            msg.get("detections"),
            msg.get("observations"),
            msg.get("rejections"),
            msg.get("events"),
            float(latency) if isinstance(latency, int | float) else None,
        )


@dataclass(frozen=True)
class ErrorMsg:
    """``error``: a message the server could not use; the connection stays open. An error for a frame's
    ``seq`` means that frame is done (refused: not mapped, and acked as rejected); sending it again
    unchanged is refused again."""

    TYPE: ClassVar[str] = "error"

    code: str
    """machine-readable: ``bad_msgpack``, ``bad_hello``, ``bad_depth``, ``bad_tf``, ... (docs/protocol.md)"""
    message: str
    """what was expected and what came"""
    seq: int | None = None
    """the refused frame's sequence number, or nil for a message that is not a frame (or has none)"""

    @classmethod
    def of(cls, exc: ProtocolError) -> ErrorMsg:
        return cls(exc.code, str(exc), exc.seq)

    def to_json(self) -> dict[str, Any]:
        return {**_header(self.TYPE), "seq": self.seq, "code": self.code, "message": self.message}

    @classmethod
    def from_json(cls, msg: Mapping[str, Any]) -> ErrorMsg:
        return cls(str(msg.get("code", "")), str(msg.get("message", "")), seq_of(msg))


def error_message(code: str, message: str, seq: int | None = None) -> dict[str, Any]:
    """An ``error``'s map (:class:`ErrorMsg`)."""
    return ErrorMsg(code, message, seq).to_json()


Reply = Welcome | Ack | ErrorMsg
"""A message the server sends."""

SERVER_MESSAGES: dict[str, type] = {"welcome": Welcome, "ack": Ack, "error": ErrorMsg}
"""The messages the server sends, by ``type``."""


def read_reply(msg: Mapping[str, Any]) -> Reply | None:
    """A server message from :func:`unpack`'s map; None for a type this client does not know (a newer
    server's addition). A malformed one is a ProtocolError ``bad_message``."""
    if msg.get("type") == "welcome":
        return Welcome.from_json(msg)
    if msg.get("type") == "ack":
        return Ack.from_json(msg)
    if msg.get("type") == "error":
        return ErrorMsg.from_json(msg)
    return None
