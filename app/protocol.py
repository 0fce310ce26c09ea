"""The robot feed protocol: binary msgpack messages over the websocket ``/api/v1/robots/{robot_id}/stream``.

Version 1. Every message is a msgpack map with ``type`` (str) and ``v`` (int, the protocol version).
Units: metres, radians, nanoseconds since the epoch (ROS stamps); transforms are ``translation``
``[x, y, z]`` plus ``rotation`` ``[x, y, z, w]`` (ROS quaternion order), parent <- child.

Robot -> server
---------------
``hello`` (first message; sent again after a reconnect)
    ``map``           str, name of the map (a floor) being mapped
    ``camera_info``   map, sensor_msgs/CameraInfo fields: ``width``, ``height`` (at most 4096 x 4096
                      by default, :class:`Limits`), ``k`` (9 floats,
                      row-major), ``d`` (distortion), ``distortion_model`` ("plumb_bob" or
                      "rational_polynomial"; "" when ``d`` is all zero)
    ``camera_frame``  str, the optical frame of the images (z forward, x right, y down)
    ``base_frame``    str, the robot frame that TF links to ``fixed_frame`` (default "base_link")
    ``fixed_frame``   str, default "map"
    ``T_base_camera`` transform, the static TF base_frame <- camera_frame
    ``depth_encoding`` "16UC1" (uint16 millimetres) or "32FC1" (float32 metres)
    ``client``        str, optional, free text (name and version of the client)
    ``session_id``    int, optional: continue this session (the ``session_id`` of an earlier
                      ``welcome``; a reconnecting client sends it). Without it the robot's open session
                      on this map is ended and a new one starts, so a restarted robot that numbers its
                      frames from 0 again is mapped, not ignored as duplicates.

``frame``
    ``seq``           int in [0, 2^53), strictly increasing over a robot's session (reconnects included)
    ``stamp_ns``      int, the image stamp
    ``depth``         map ``{format, data}``: ``format`` "png16" (16-bit PNG, 16UC1 only), "raw"
                      (little-endian rows of ``depth_encoding``), "raw+zstd" or "raw+lz4"
                      (raw, compressed as one zstd / lz4 frame); (height, width) as in ``camera_info``
    ``color``         map ``{format, data}``, optional: "jpeg" or "png", 8-bit BGR/RGB order as
                      encoded by OpenCV (decoded as BGR), same size as depth. Required when the server
                      runs the detector.
    ``tf``            list of TF edges ``{parent, child, stamp_ns, translation, rotation}``, optional:
                      the dynamic transforms published since the previous frame (the server looks the
                      pose up at the image stamp, interpolating)
    ``T_map_camera``  16 floats (row-major 4x4), optional: the pose directly, instead of ``tf``
    ``detections``    list, optional (edge inference: the robot ran the model): each
                      ``{class, score, box: [x0, y0, x1, y1], rle: [counts]}`` (row-major runs starting
                      with background, see :mod:`engine.masks`; the runs cover the image exactly) or
                      ``polygons: [[[x, y], ...], ...]``. At most ``max_detections`` per frame (256 by
                      default), whose masks decode to at most ``max_mask_megapixels`` (:class:`Limits`)

``tf``      ``edges``: TF edges as above, between frames (e.g. 100 Hz odometry)
``bye``     the patrol is over: the session is closed

Server -> robot
---------------
``welcome`` ``session_id``, ``map_id``, ``last_seq`` (the highest sequence number mapped in this
            session, -1 for a new one: continue after it; rejected and dropped frames do not
            count), ``resumed`` (bool: the hello's
            ``session_id`` was open and is continued), ``queue_frames``,
            ``detector`` ("edge" or the model's name)
``ack``     ``seq``, ``status`` ("accepted", "dropped" (the queue was full: a newer frame replaced it),
            "rejected" (bad frame; ``reason``), "duplicate" (seq not above the last mapped or
            a still queued frame's)), ``reason``,
            ``detections`` (list of ``{class, score, box}``), ``observations`` (int), ``rejections``
            (``{reason: count}`` of detections not turned into observations), ``events`` (list of
            ``{kind, id, class, reason}``, landmark ids as in the REST API), ``latency_ms`` (server time
            from receipt to ack)
``error``   ``seq`` (or nil), ``code``, ``message``: a bad message; the connection stays open. An
            error for a frame's ``seq`` means that frame is done (refused: not mapped); sending
            it again unchanged is refused again

The server closes the connection only for protocol violations: a text message (1003), a message
larger than the size limit (1009, refused before it is read), a bad or missing API key (4401 / 4403).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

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
MAX_INT64 = 2**63
MAX_SEQ = 2**53
"""Frame sequence numbers are below this: exact in JSON (the REST API, the dashboard) and far beyond any patrol."""
DEPTH_FORMATS = ("png16", "raw", "raw+zstd", "raw+lz4")
COLOR_FORMATS = ("jpeg", "png")

CLOSE_UNSUPPORTED = 1003
CLOSE_TOO_BIG = 1009
CLOSE_UNAUTHORIZED = 4401
CLOSE_FORBIDDEN = 4403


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


# ------------------------------------------------------------------ helpers
def pack(message: Mapping[str, Any]) -> bytes:
    out: bytes = msgpack.packb(dict(message), use_bin_type=True)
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


def seq_of(msg: Mapping[str, Any]) -> int | None:
    """The message's ``seq`` if it is an integer (not yet range-checked)."""
    seq = msg.get("seq")
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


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


def transform_fields(T: NDArray[np.float64]) -> dict[str, list[float]]:
    """``{translation, rotation}`` of a 4x4 transform (quaternion x, y, z, w)."""
    p, q = pq_from_transform(T)
    return {"translation": [float(v) for v in p], "rotation": [float(v) for v in q]}


# ------------------------------------------------------------------ hello
def _is_json(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        return False
    return True


@dataclass(frozen=True)
class Hello:
    map_name: str
    intrinsics: CameraIntrinsics
    camera_frame: str
    base_frame: str
    fixed_frame: str
    T_base_camera: NDArray[np.float64]
    depth_encoding: str
    client: str = ""
    raw: dict[str, Any] = field(default_factory=dict)
    session_id: int | None = None


def parse_hello(msg: Mapping[str, Any], limits: Limits = DEFAULT_LIMITS) -> Hello:
    if msg.get("type") != "hello":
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
    if enc not in ("16UC1", "32FC1"):
        raise ProtocolError("bad_hello", f"hello.depth_encoding must be '16UC1' or '32FC1', got {enc!r}")
    frames = {}
    for key, default in (("camera_frame", None), ("base_frame", "base_link"), ("fixed_frame", "map")):
        value = msg.get(key, default)
        if not isinstance(value, str) or not value:
            raise ProtocolError("bad_hello", f"hello.{key} must be a frame name, got {value!r}")
        frames[key] = value
    T = _transform(msg.get("T_base_camera"), "hello.T_base_camera")
    session_id = msg.get("session_id")
    if session_id is not None and (
        not isinstance(session_id, int) or isinstance(session_id, bool) or not 1 <= session_id < MAX_INT64
    ):
        raise ProtocolError("bad_hello", f"hello.session_id must be an integer in [1, 2^63), got {session_id!r}")
    # The session keeps the hello as JSON: fields JSON cannot hold (bytes, NaN, a non-string key) are left out.
    raw = {
        k: v
        for k, v in msg.items()
        if isinstance(k, str) and k != "camera_info" and isinstance(v, str | int | float | list | dict) and _is_json(v)
    }
    raw["camera_info"] = K.to_camera_info()
    return Hello(
        name.strip(),
        K,
        frames["camera_frame"],
        frames["base_frame"],
        frames["fixed_frame"],
        T,
        str(enc),
        str(msg.get("client", "")),
        raw,
        session_id,
    )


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
    return {
        "type": "hello",
        "v": PROTOCOL_VERSION,
        "map": map_name,
        "camera_info": intrinsics.to_camera_info(),
        "camera_frame": camera_frame,
        "base_frame": base_frame,
        "fixed_frame": fixed_frame,
        "T_base_camera": transform_fields(T_base_camera),
        "depth_encoding": depth_encoding,
        "client": client,
    }


# ------------------------------------------------------------------ frames
@dataclass(frozen=True)
class TFEdgeMsg:
    parent: str
    child: str
    stamp_ns: int
    T: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Frame:
    seq: int
    stamp_ns: int
    depth_m: NDArray[np.float32]
    color: NDArray[np.uint8] | None
    tf: list[TFEdgeMsg]
    T_map_camera: NDArray[np.float64] | None
    detections: Detections | None


def parse_tf_edges(items: Any, seq: int | None = None) -> list[TFEdgeMsg]:
    if items is None:
        return []
    if not isinstance(items, list):
        raise ProtocolError("bad_tf", "tf must be a list of edges", seq)
    edges = []
    for i, e in enumerate(items):
        if not isinstance(e, Mapping) or not isinstance(e.get("parent"), str) or not isinstance(e.get("child"), str):
            raise ProtocolError("bad_tf", f"tf[{i}] needs parent and child frame names", seq)
        stamp = e.get("stamp_ns")
        if not isinstance(stamp, int) or isinstance(stamp, bool) or not 0 <= stamp < MAX_INT64:
            raise ProtocolError("bad_tf", f"tf[{i}].stamp_ns must be an integer in [0, 2^63) (nanoseconds)", seq)
        try:
            T = _transform(e, f"tf[{i}] {e['parent']}<-{e['child']}")
        except ProtocolError as exc:
            raise ProtocolError(exc.code, str(exc), seq) from exc
        edges.append(TFEdgeMsg(e["parent"], e["child"], stamp, T))
    return edges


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


def decode_frame(msg: Mapping[str, Any], hello: Hello, limits: Limits = DEFAULT_LIMITS) -> Frame:
    """Validate and decode a ``frame`` message (CPU work: call it off the event loop)."""
    seq = seq_of(msg)
    if seq is None or not 0 <= seq < MAX_SEQ:
        raise ProtocolError("bad_frame", f"frame.seq must be an integer in [0, 2^53), got {msg.get('seq')!r}")
    stamp = msg.get("stamp_ns")
    if not isinstance(stamp, int) or isinstance(stamp, bool) or not 0 <= stamp < MAX_INT64:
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
                "bad_color", f"colour is {img.shape[1]}x{img.shape[0]}, depth is {depth.shape[1]}x{depth.shape[0]}", seq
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
    tf = parse_tf_edges(msg.get("tf"), seq)
    dets = parse_detections(msg["detections"], hello, seq, limits) if msg.get("detections") is not None else None
    return Frame(seq, stamp, depth, color, tf, T, dets)


def encode_depth_blob(depth: NDArray[Any], fmt: str = "png16", level: int = 1) -> dict[str, Any]:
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


def encode_color_blob(bgr: NDArray[np.uint8], fmt: str = "jpeg", quality: int = 85) -> dict[str, Any]:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr, params)
    if not ok:
        raise ValueError(f"{fmt} encoding failed")
    return {"format": fmt, "data": buf.tobytes()}


def detections_fields(det: Detections) -> list[dict[str, Any]]:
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


def tf_fields(parent: str, child: str, stamp_ns: int, T: NDArray[np.float64]) -> dict[str, Any]:
    return {"parent": parent, "child": child, "stamp_ns": int(stamp_ns), **transform_fields(T)}


def frame_message(
    seq: int,
    stamp_ns: int,
    depth: dict[str, Any],
    color: dict[str, Any] | None = None,
    tf: list[dict[str, Any]] | None = None,
    T_map_camera: NDArray[np.float64] | None = None,
    detections: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    msg: dict[str, Any] = {"type": "frame", "v": PROTOCOL_VERSION, "seq": int(seq), "stamp_ns": int(stamp_ns)}
    msg["depth"] = depth
    if color is not None:
        msg["color"] = color
    if tf:
        msg["tf"] = tf
    if T_map_camera is not None:
        msg["T_map_camera"] = [float(v) for v in np.asarray(T_map_camera, dtype=np.float64).reshape(-1)]
    if detections is not None:
        msg["detections"] = detections
    return msg


def error_message(code: str, message: str, seq: int | None = None) -> dict[str, Any]:
    return {"type": "error", "v": PROTOCOL_VERSION, "seq": seq, "code": code, "message": message}
