"""Write ROS 2 bags from a recorded simulated sequence, as a RealSense-style robot would record them."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.protocol import detections_fields
from app.ros import compressed_depth_data, detections_json, transform_stamped, write_bag
from app.simrobot import frame_messages, recorded_source
from engine.depth import encode_depth
from engine.sim.noise import noise_preset, oracle_detect
from engine.sim.sequence import replay
from engine.stamps import to_ros_time
from engine.transforms import F64, interpolate_transform

CAMERA_FRAME = "camera_color_optical_frame"
COLOR_RAW = "/camera/color/image_raw"
COLOR_COMPRESSED = "/camera/color/image_raw/compressed"
DEPTH_RAW = "/camera/aligned_depth_to_color/image_raw"
DEPTH_COMPRESSED = "/camera/aligned_depth_to_color/image_raw/compressedDepth"
CAMERA_INFO = "/camera/color/camera_info"
DETECTIONS = "/semmap/detections"
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
MS = 1_000_000


@dataclass(frozen=True)
class BagSpec:
    storage: str = "sqlite3"
    color: str | None = "raw"  # "raw" (rgb8), "bgr8", "mono8", "compressed" (JPEG), "png", or None
    depth: str | None = "16UC1"  # "16UC1", "32FC1", "compressedDepth", or None (no depth topic)
    detections: bool = True
    camera_info: bool = True
    tf: bool = True
    tf_offset_ns: int = 0
    """Resample /tf at the sim's TF stamps + this offset (interpolated), so no TF sample lies on an image stamp."""
    image_delay_ns: int = 0
    """Record images this much after their stamp (transport delay): TF received by then is newer."""
    static_chain: bool = False
    """/tf_static as base_link -> camera_link -> optical frame instead of one edge."""
    map_frame: str = "map"
    world_up: str = "z"
    """The fixed frame's up axis: "y" or "-y" record the patrol in a vision-style world (the map turned on its side)."""
    frames: int | None = None


def _header(stamp: int) -> dict[str, Any]:
    return {"stamp": to_ros_time(stamp), "frame_id": CAMERA_FRAME}


def _image(stamp: int, arr: np.ndarray, encoding: str) -> dict[str, Any]:
    h, w = arr.shape[:2]
    data = np.ascontiguousarray(arr).tobytes()
    return {"header": _header(stamp), "height": h, "width": w, "encoding": encoding, "is_bigendian": 0,
            "step": len(data) // h, "data": data}  # fmt: skip


def sequence_messages(sequence: Path) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
    """The sequence's hello and protocol frames (oracle detections: the engine-direct reference's input)."""
    src = recorded_source(sequence)
    return src, src.hello(), list(frame_messages(src, color=False))


def write_sequence_bag(sequence: Path, out: Path, spec: BagSpec = BagSpec()) -> Path:
    """A rosbag2 of the recorded sequence: colour, depth, camera info, /tf at the sequence's TF rate, the
    camera's static transform on /tf_static, and the oracle's detections (same random stream as
    :func:`app.simrobot.frame_messages`) on /semmap/detections."""
    src = recorded_source(sequence)
    noise = noise_preset(src.noise)
    classes = {o.id: o.kind for o in src.world.objects if o.detectable}
    distractors = {o.id for o in src.world.objects if not o.detectable}
    rng = np.random.default_rng([src.seed, 2])
    info = src.intrinsics.to_camera_info()
    msgs: list[tuple[str, str, dict[str, Any], int]] = []
    frames = list(replay(sequence))[: spec.frames]
    t0 = frames[0].stamp_ns
    if spec.static_chain:
        from engine.sim.robot import T_LINK_OPTICAL
        from engine.transforms import invert_transform

        T_base_link = src.T_base_camera @ invert_transform(T_LINK_OPTICAL)
        statics = [
            transform_stamped("base_link", "camera_link", t0, T_base_link),
            transform_stamped("camera_link", CAMERA_FRAME, t0, T_LINK_OPTICAL),
        ]
    else:
        statics = [transform_stamped("base_link", CAMERA_FRAME, t0, src.T_base_camera)]
    msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": statics}, max(t0 - MS, 0)))
    samples: list[tuple[int, F64, F64]] = []
    for f in frames:
        for a, b in zip(f.tf[0::2], f.tf[1::2], strict=True):
            samples.append((a.stamp_ns, a.T, b.T))
    if spec.tf:
        if spec.tf_offset_ns:
            shifted = []
            for (s0, m0, o0), (s1, m1, o1) in itertools.pairwise(samples):
                alpha = spec.tf_offset_ns / (s1 - s0)
                shifted.append(
                    (s0 + spec.tf_offset_ns, interpolate_transform(m0, m1, alpha), interpolate_transform(o0, o1, alpha))
                )
            samples = shifted
        from app.ros._replay import up_transform

        T_world_map = np.linalg.inv(up_transform(spec.world_up))
        for s, T_map_odom, T_odom_base in samples:
            tfs = [
                transform_stamped(spec.map_frame, "odom", s, T_world_map @ T_map_odom),
                transform_stamped("odom", "base_link", s, T_odom_base),
            ]
            msgs.append(("/tf", "tf2_msgs/msg/TFMessage", {"transforms": tfs}, s))
    for f in frames:
        st, t_rec = f.stamp_ns, f.stamp_ns + spec.image_delay_ns
        det = oracle_detect(f.instance_ids, classes, noise.detector, rng, distractors)
        if spec.camera_info:
            msgs.append((CAMERA_INFO, "sensor_msgs/msg/CameraInfo", {**info, "header": _header(st)}, t_rec))
        mm = encode_depth(f.depth_m, "16UC1")
        if spec.depth == "16UC1":
            msgs.append((DEPTH_RAW, IMAGE, _image(st, mm, "16UC1"), t_rec))
        elif spec.depth is None:
            pass
        elif spec.depth == "32FC1":
            metres = mm.astype(np.float32) * np.float32(0.001)  # the exact float the 16UC1 decoder gives
            metres[mm == 0] = np.nan
            msgs.append((DEPTH_RAW, IMAGE, _image(st, metres, "32FC1"), t_rec))
        else:
            fmt, data = compressed_depth_data(mm)
            msgs.append((DEPTH_COMPRESSED, COMPRESSED, {"header": _header(st), "format": fmt, "data": data}, t_rec))
        bgr = f.color
        if spec.color in ("raw", "bgr8", "mono8"):
            import cv2

            if spec.color == "raw":
                img = _image(st, bgr[..., ::-1], "rgb8")
            elif spec.color == "bgr8":
                img = _image(st, bgr, "bgr8")
            else:
                img = _image(st, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), "mono8")
            msgs.append((COLOR_RAW, IMAGE, img, t_rec))
        elif spec.color in ("compressed", "png"):
            import cv2

            ext = ".jpg" if spec.color == "compressed" else ".png"
            data = cv2.imencode(ext, bgr)[1].tobytes()
            fmt = "rgb8; jpeg compressed bgr8" if spec.color == "compressed" else "rgb8; png compressed bgr8"
            msgs.append((COLOR_COMPRESSED, COMPRESSED, {"header": _header(st), "format": fmt, "data": data}, t_rec))
        if spec.detections:
            text = detections_json(st, detections_fields(det))
            msgs.append((DETECTIONS, "std_msgs/msg/String", {"data": text}, t_rec))
    msgs.sort(key=lambda m: m[3])
    return write_bag(out, msgs, spec.storage)
