"""Message conversion on rosbags' message classes (the field names rclpy's messages have)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.ros import (
    FrameAssembler,
    RosConversionError,
    color_from_message,
    compressed_depth_data,
    depth_from_message,
    plan_topics,
    to_ros,
)
from engine.camera import CameraIntrinsics
from engine.stamps import to_ros_time

IMAGE, COMPRESSED, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
rng = np.random.default_rng(7)


def _image(arr: np.ndarray, encoding: str, pad: int = 0, big_endian: bool = False, stamp: int = 0) -> object:
    h, w = arr.shape[:2]
    a = arr.astype(arr.dtype.newbyteorder(">")) if big_endian else arr
    rows = a.reshape(h, -1).view(np.uint8)
    data = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1).tobytes()
    return to_ros(IMAGE, {"header": {"stamp": to_ros_time(stamp)}, "height": h, "width": w, "encoding": encoding,
                          "is_bigendian": int(big_endian), "step": rows.shape[1] + pad, "data": data})  # fmt: skip


def _compressed(fmt: str, data: bytes, stamp: int = 0) -> object:
    return to_ros(COMPRESSED, {"header": {"stamp": to_ros_time(stamp)}, "format": fmt, "data": data})


@pytest.mark.parametrize(("pad", "big_endian"), [(0, False), (6, False), (0, True)])
def test_16uc1_image_decodes_to_metres_with_padding_and_byte_order(pad: int, big_endian: bool) -> None:
    mm = rng.integers(0, 9000, (24, 32)).astype(np.uint16)
    got = depth_from_message(_image(mm, "16UC1", pad, big_endian))
    want = mm.astype(np.float32) * np.float32(0.001)
    want[(want < 0.2) | (want > 8.0)] = 0
    np.testing.assert_array_equal(got, want)


def test_32fc1_nan_is_no_reading() -> None:
    m = rng.uniform(0.5, 5.0, (10, 12)).astype(np.float32)
    m[2, 3] = np.nan
    got = depth_from_message(_image(m, "32FC1"))
    assert got[2, 3] == 0 and got[0, 0] == m[0, 0]


def test_compressed_depth_16uc1_is_lossless_and_32fc1_within_quantisation() -> None:
    mm = rng.integers(200, 8000, (24, 32)).astype(np.uint16)
    mm[0, :5] = 0
    fmt, data = compressed_depth_data(mm)
    assert fmt == "16UC1; compressedDepth png" and data[12:16] == b"\x89PNG"
    np.testing.assert_array_equal(depth_from_message(_compressed(fmt, data)), mm.astype(np.float32) * np.float32(0.001))
    m = mm.astype(np.float32) / 1000
    m[mm == 0] = np.nan
    fmt, data = compressed_depth_data(m)
    got = depth_from_message(_compressed(fmt, data))
    ok = mm > 0
    assert np.all(got[~ok] == 0)
    # inverse-depth quantisation (depth_quantization 100): error about z^2 / 10100 m
    assert np.all(np.abs(got[ok] - m[ok]) <= m[ok] ** 2 / 10100 + 1e-6)
    with pytest.raises(RosConversionError, match="RVL"):
        depth_from_message(_compressed("16UC1; compressedDepth rvl", data))


def test_colour_encodings_become_bgr() -> None:
    bgr = rng.integers(0, 255, (8, 10, 3)).astype(np.uint8)
    np.testing.assert_array_equal(color_from_message(_image(bgr[..., ::-1].copy(), "rgb8")), bgr)
    np.testing.assert_array_equal(color_from_message(_image(bgr, "bgr8", pad=2)), bgr)
    gray = bgr[..., 0].copy()
    np.testing.assert_array_equal(color_from_message(_image(gray, "mono8")), np.repeat(gray[..., None], 3, axis=2))
    png = cv2.imencode(".png", bgr)[1].tobytes()
    np.testing.assert_array_equal(color_from_message(_compressed("bgr8; png compressed bgr8", png)), bgr)
    with pytest.raises(RosConversionError, match="encoding 'yuv422' unsupported"):
        color_from_message(_image(bgr[..., :2].copy(), "yuv422"))


def test_topics_are_found_from_types_and_camera_naming() -> None:
    realsense = {
        "/camera/color/image_raw": IMAGE,
        "/camera/color/image_raw/compressed": COMPRESSED,
        "/camera/color/camera_info": INFO,
        "/camera/depth/image_rect_raw": IMAGE,
        "/camera/depth/camera_info": INFO,
        "/camera/aligned_depth_to_color/image_raw": IMAGE,
        "/camera/aligned_depth_to_color/camera_info": INFO,
        "/camera/infra1/image_rect_raw": IMAGE,
        "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage",
    }
    p = plan_topics(realsense)
    assert (p.depth, p.color, p.camera_info) == (
        "/camera/aligned_depth_to_color/image_raw",
        "/camera/color/image_raw",
        "/camera/aligned_depth_to_color/camera_info",
    )
    assert (p.tf, p.tf_static, p.detections) == ("/tf", "/tf_static", None)
    p = plan_topics(realsense, depth="/camera/depth/image_rect_raw", no_color=True)
    assert (p.depth, p.color, p.camera_info) == ("/camera/depth/image_rect_raw", None, "/camera/depth/camera_info")
    compressed_only = {
        "/cam/rgb/image_raw/compressed": COMPRESSED,
        "/cam/depth/image_raw/compressedDepth": COMPRESSED,
        "/cam/rgb/camera_info": INFO,
    }
    p = plan_topics(compressed_only)
    assert (p.depth, p.color, p.camera_info) == (
        "/cam/depth/image_raw/compressedDepth",
        "/cam/rgb/image_raw/compressed",
        "/cam/rgb/camera_info",
    )


def test_colour_is_paired_by_stamp_within_the_slop_and_depth_released_in_stamp_order() -> None:
    K = CameraIntrinsics.from_fov(8, 6, 1.0)
    asm = FrameAssembler(K, "map", "cam", [], slop_ns=10_000_000, wait_ns=60_000_000)
    mm = np.full((6, 8), 1000, np.uint16)
    col = np.zeros((6, 8, 3), np.uint8)
    out = []
    for name, stamp in [("color", 95), ("depth", 100), ("depth", 200), ("depth", 150), ("color", 152), ("color", 230)]:
        msg = (
            _image(mm, "16UC1", stamp=stamp * 1_000_000)
            if name == "depth"
            else _image(col, "bgr8", stamp=stamp * 1_000_000)
        )
        out += asm.push(name, msg)
    out += asm.flush()
    assert [f.stamp_ns // 1_000_000 for f in out] == [100, 150, 200]
    assert [f.color is not None for f in out] == [True, True, False]  # 230 is 30 ms from 200: outside the slop
    assert all(f.drop_reason == "tf_not_connected" for f in out)  # no TF at all: no pose, never a guess
    assert asm.stats.color_without_depth == 1
