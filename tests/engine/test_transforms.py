from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine import TransformError
from engine.transforms import (
    as_transform,
    compose,
    interpolate_transform,
    invert_transform,
    matrix_to_quaternion,
    pq_from_transform,
    quaternion_to_matrix,
    ros_pose_from_transform,
    transform_from_pq,
    transform_from_ros_pose,
    transform_points,
)

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
unit = st.floats(-1, 1, allow_nan=False)


@st.composite
def quaternions(draw: st.DrawFn) -> np.ndarray:
    q = np.array([draw(unit), draw(unit), draw(unit), draw(unit)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return q / np.linalg.norm(q)


@st.composite
def transforms(draw: st.DrawFn) -> np.ndarray:
    return transform_from_pq([draw(finite), draw(finite), draw(finite)], draw(quaternions()))


@given(transforms())
def test_identity_is_neutral(T: np.ndarray) -> None:
    np.testing.assert_allclose(compose(np.eye(4), T), T, atol=1e-12)
    np.testing.assert_allclose(compose(T, np.eye(4)), T, atol=1e-12)


@given(transforms())
def test_inverse_composes_to_identity(T: np.ndarray) -> None:
    np.testing.assert_allclose(compose(T, invert_transform(T)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(compose(invert_transform(T), T), np.eye(4), atol=1e-9)


@given(transforms(), transforms(), transforms())
def test_composition_is_associative_and_maps_points(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    np.testing.assert_allclose(compose(compose(A, B), C), compose(A, compose(B, C)), atol=1e-8)
    p = np.array([[0.3, -1.2, 2.0]])
    np.testing.assert_allclose(
        transform_points(compose(A, B), p), transform_points(A, transform_points(B, p)), atol=1e-8
    )


@given(quaternions())
def test_quaternion_round_trip_up_to_sign(q: np.ndarray) -> None:
    back = matrix_to_quaternion(quaternion_to_matrix(q))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


def test_quaternion_uses_ros_field_order() -> None:
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45) turns +x into +y.
    R = quaternion_to_matrix([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@settings(max_examples=50)
@given(transforms(), transforms())
def test_interpolation_hits_its_end_points(A: np.ndarray, B: np.ndarray) -> None:
    np.testing.assert_allclose(interpolate_transform(A, B, 0.0), A, atol=1e-12)
    np.testing.assert_allclose(interpolate_transform(A, B, 1.0), B, atol=1e-12)
    mid = interpolate_transform(A, B, 0.5)
    as_transform(mid)  # still a rigid transform
    np.testing.assert_allclose(mid[:3, 3], (A[:3, 3] + B[:3, 3]) / 2, atol=1e-9)


def test_interpolation_halves_the_rotation_angle() -> None:
    A = np.eye(4)
    B = transform_from_pq([0, 0, 0], [0, 0, math.sin(0.5), math.cos(0.5)])  # 1 rad about z
    mid = interpolate_transform(A, B, 0.5)
    assert math.isclose(math.atan2(mid[1, 0], mid[0, 0]), 0.5, abs_tol=1e-9)


def test_ros_pose_round_trip() -> None:
    T = transform_from_pq([1.0, -2.0, 0.5], [0.1, 0.2, 0.3, 0.9])
    pose = ros_pose_from_transform(T)
    assert set(pose) == {"position", "orientation"}
    np.testing.assert_allclose(transform_from_ros_pose(pose), T, atol=1e-12)
    p, _q = pq_from_transform(T)
    np.testing.assert_allclose(p, [1.0, -2.0, 0.5])


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.eye(3), "shape"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 1.0]]), "bottom row"),
        ("not a matrix", "numeric"),
    ],
)
def test_bad_transforms_are_refused(bad: object, message: str) -> None:
    with pytest.raises(TransformError, match=message):
        as_transform(bad)  # type: ignore[arg-type]


def test_bad_poses_are_refused() -> None:
    with pytest.raises(TransformError, match="NaN"):
        transform_from_ros_pose(
            {"position": {"x": math.nan, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
        )
    with pytest.raises(TransformError, match="zero norm"):
        transform_from_ros_pose({"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}})
    with pytest.raises(TransformError, match="expected"):
        transform_from_ros_pose({"position": [0, 0, 0]})
