from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from engine import CalibrationError, CameraIntrinsics, DepthError, DepthRange, InputError, decode_depth, encode_depth

INFO = {"k": [525.0, 0, 319.5, 0, 525.0, 239.5, 0, 0, 1], "d": [0, 0, 0, 0, 0], "width": 640, "height": 480}


def test_from_camera_info() -> None:
    K = CameraIntrinsics.from_camera_info({**INFO, "distortion_model": "plumb_bob"})
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (525.0, 525.0, 319.5, 239.5, 640, 480)
    assert CameraIntrinsics.from_camera_info(K.to_camera_info()) == K


def test_open3d_json_is_column_major(fixtures) -> None:  # type: ignore[no-untyped-def]
    K = CameraIntrinsics.from_open3d_json(fixtures / "redwood-rgbd" / "camera_primesense.json")
    assert (K.fx, K.fy, K.cx, K.cy) == (525.0, 525.0, 319.5, 239.5)


@pytest.mark.parametrize(
    ("info", "message"),
    [
        ({**INFO, "k": [0.0] * 9}, "uncalibrated"),
        ({**INFO, "k": [525.0, 0, 319.5]}, "9 elements"),
        ({**INFO, "k": [525.0, 3.0, 319.5, 0, 525.0, 239.5, 0, 0, 1]}, "pinhole"),
        ({**INFO, "k": [525.0, 0, 900.0, 0, 525.0, 239.5, 0, 0, 1]}, "outside"),
        ({**INFO, "width": 0}, "positive"),
        ({**INFO, "k": [-5.0, 0, 319.5, 0, 525.0, 239.5, 0, 0, 1]}, "positive"),
        ({**INFO, "distortion_model": "fancy"}, "unsupported"),
        ({"k": INFO["k"]}, "width"),
    ],
)
def test_bad_calibration_is_refused(info: dict, message: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(CalibrationError, match=message):
        CameraIntrinsics.from_camera_info(info)


@given(st.integers(0, 639), st.integers(0, 479), st.floats(0.2, 10.0))
def test_backproject_then_project_returns_the_pixel(u: int, v: int, z: float) -> None:
    K = CameraIntrinsics.from_camera_info(INFO)
    p = K.backproject([u], [v], [z])
    pu, pv, pz = K.project(p)
    assert abs(pu[0] - u) < 1e-3 and abs(pv[0] - v) < 1e-3 and abs(pz[0] - z) < 1e-9


def test_distorted_camera_round_trips() -> None:
    K = CameraIntrinsics.from_camera_info({**INFO, "d": [-0.28, 0.07, 0.0005, -0.0003, 0.0]})
    u, v = np.array([10, 320, 600, 100]), np.array([20, 240, 450, 400])
    pu, pv, _ = K.project(K.backproject(u, v, [2.0] * 4))
    np.testing.assert_allclose(pu, u, atol=0.05)
    np.testing.assert_allclose(pv, v, atol=0.05)


def test_visibility_uses_depth_for_occlusion() -> None:
    K = CameraIntrinsics.from_camera_info(INFO)
    depth = np.full((480, 640), 3.0, np.float32)
    depth[:, :320] = 1.0  # something at 1 m covers the left half
    pts = np.array([[-0.5, 0.0, 2.0], [0.5, 0.0, 2.0], [0.0, 0.0, -1.0], [5.0, 0.0, 2.0], [0.5, 0.0, 9.0]])
    vis = K.visible(pts, depth, max_range_m=6.0)
    assert vis.tolist() == [False, True, False, False, False]  # occluded, visible, behind, outside, too far
    depth[:, 320:] = 0.0  # no reading is not evidence
    assert not K.visible(pts[1:2], depth).any()


def test_16uc1_millimetres_with_zero_as_no_reading() -> None:
    raw = np.array([[0, 1000, 65535], [150, 2500, 8001]], np.uint16)
    d = decode_depth(raw, "16UC1", DepthRange(0.2, 8.0))
    np.testing.assert_allclose(d, [[0, 1.0, 0], [0, 2.5, 0]], atol=1e-6)
    assert d.dtype == np.float32


def test_32fc1_metres_with_nan_and_inf_as_no_reading() -> None:
    raw = np.array([[np.nan, 1.25, np.inf, -np.inf, 0.1]], np.float32)
    np.testing.assert_allclose(decode_depth(raw, "32FC1"), [[0, 1.25, 0, 0, 0]])
    np.testing.assert_allclose(
        decode_depth(encode_depth(decode_depth(raw, "32FC1"), "32FC1"), "32FC1"), [[0, 1.25, 0, 0, 0]]
    )


@pytest.mark.parametrize(
    ("raw", "encoding", "message"),
    [
        (np.zeros((4, 4), np.float32), "16UC1", "uint16"),
        (np.zeros((4, 4), np.uint16), "32FC1", "float32"),
        (np.zeros((4, 4, 3), np.uint16), "16UC1", "2-D"),
        (np.zeros((4, 4), np.uint16), "mono8", "unsupported.*16UC1, 32FC1"),
    ],
)
def test_bad_depth_is_refused(raw: np.ndarray, encoding: str, message: str) -> None:
    with pytest.raises(DepthError, match=message):
        decode_depth(raw, encoding)


def test_real_primesense_depth_decodes(fixtures) -> None:  # type: ignore[no-untyped-def]
    raw = cv2.imread(str(fixtures / "redwood-rgbd" / "depth" / "00000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (480, 640)
    d = decode_depth(raw, "16UC1")
    valid = d > 0
    assert 0.5 < valid.mean() < 1.0  # real sensor: holes exist, most pixels read
    assert 1.0 < float(np.median(d[valid])) < 4.0
    K = CameraIntrinsics.from_open3d_json(fixtures / "redwood-rgbd" / "camera_primesense.json")
    pts = K.backproject_image(d)
    assert len(pts) == int(valid.sum()) and math.isclose(float(pts[:, 2].max()), float(d.max()), rel_tol=1e-6)
    with pytest.raises(InputError, match="camera is 640x480"):
        K.backproject_image(d[:100])
