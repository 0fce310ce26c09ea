"""Rigid transforms: 4x4 homogeneous matrices named ``T_<target>_<source>``.

Conventions (see ``engine/__init__.py`` for the whole page):
- ``p_target = T_target_source @ p_source``; ``T_a_c = T_a_b @ T_b_c``.
- Quaternions are ``(x, y, z, w)`` -- ROS ``geometry_msgs/Quaternion`` field order -- at every edge;
  Hamilton convention, active rotation, unit norm (inputs are normalised, zero norm is refused).
- Interpolation is what tf2 does: linear in translation, spherical (slerp) in rotation.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.errors import TransformError

F64 = NDArray[np.float64]

_ORTHO_TOL = 1e-5


def as_transform(T: ArrayLike, name: str = "transform") -> F64:
    """Validate a rigid transform and return it as a float64 (4, 4) array.

    Refuses wrong shapes, non-finite entries, a bottom row other than ``[0, 0, 0, 1]``, and a
    rotation block that is not orthonormal with determinant +1 (tolerance 1e-5).
    """
    try:
        arr = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TransformError(f"{name}: expected a 4x4 numeric array, got {type(T).__name__}") from exc
    if arr.shape != (4, 4):
        raise TransformError(f"{name}: expected shape (4, 4), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TransformError(f"{name}: contains NaN or Inf")
    if not np.allclose(arr[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise TransformError(f"{name}: bottom row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    R = arr[:3, :3]
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > _ORTHO_TOL:
        raise TransformError(f"{name}: rotation is not orthonormal (max |R R^T - I| = {err:.2e})")
    if np.linalg.det(R) < 0:
        raise TransformError(f"{name}: rotation has determinant -1 (a reflection)")
    return arr


def transform_from_rt(R: ArrayLike, t: ArrayLike) -> F64:
    """``T`` with rotation block ``R`` (3, 3) and translation ``t`` (3,), validated."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return as_transform(T)


def invert_transform(T: ArrayLike) -> F64:
    """``T_source_target`` from ``T_target_source`` (uses R^T, not a general inverse)."""
    M = np.asarray(T, dtype=np.float64)
    R = M[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ M[:3, 3]
    return out


def compose(*transforms: ArrayLike) -> F64:
    """Product left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    out = np.eye(4)
    for T in transforms:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: ArrayLike, points: ArrayLike) -> F64:
    """Apply ``T_target_source`` to ``points_source`` (N, 3); returns ``points_target`` (N, 3)."""
    M = np.asarray(T, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise TransformError(f"points: expected shape (N, 3), got {P.shape}")
    out: F64 = P @ M[:3, :3].T + M[:3, 3]
    return out


def quaternion_to_matrix(q: ArrayLike) -> F64:
    """Rotation matrix (3, 3) from a quaternion in ROS order ``(x, y, z, w)``."""
    arr = np.asarray(q, dtype=np.float64).reshape(-1)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise TransformError(f"quaternion: expected 4 finite numbers (x, y, z, w), got {arr.tolist()}")
    n = float(np.linalg.norm(arr))
    if n < 1e-12:
        raise TransformError("quaternion: zero norm")
    x, y, z, w = arr / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: ArrayLike) -> F64:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` from a rotation matrix (3, 3)."""
    M = np.asarray(R, dtype=np.float64)
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s, 0.25 * s]
    elif M[0, 0] > M[1, 1] and M[0, 0] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[0, 0] - M[1, 1] - M[2, 2])
        q = [0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s, (M[2, 1] - M[1, 2]) / s]
    elif M[1, 1] > M[2, 2]:
        s = 2.0 * np.sqrt(1.0 + M[1, 1] - M[0, 0] - M[2, 2])
        q = [(M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s, (M[0, 2] - M[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + M[2, 2] - M[0, 0] - M[1, 1])
        q = [(M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s, (M[1, 0] - M[0, 1]) / s]
    out = np.asarray(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    if out[3] < 0:
        out = -out
    return out


def transform_from_pq(position: ArrayLike, quaternion: ArrayLike) -> F64:
    """``T`` from a position (3,) and a quaternion ``(x, y, z, w)``."""
    return transform_from_rt(quaternion_to_matrix(quaternion), position)


def pq_from_transform(T: ArrayLike) -> tuple[F64, F64]:
    """Position (3,) and quaternion ``(x, y, z, w)`` of ``T``."""
    M = np.asarray(T, dtype=np.float64)
    return M[:3, 3].copy(), matrix_to_quaternion(M[:3, :3])


def transform_from_ros_pose(pose: Mapping[str, Any]) -> F64:
    """``T`` from a ``geometry_msgs/Pose``-shaped dict: ``position {x,y,z}``, ``orientation {x,y,z,w}``.

    Also accepts ``geometry_msgs/Transform`` field names (``translation``, ``rotation``).
    """
    try:
        p = pose["position"] if "position" in pose else pose["translation"]
        o = pose["orientation"] if "orientation" in pose else pose["rotation"]
        position = [float(p["x"]), float(p["y"]), float(p["z"])]
        quat = [float(o["x"]), float(o["y"]), float(o["z"]), float(o["w"])]
    except (KeyError, TypeError, ValueError) as exc:
        raise TransformError(
            "pose: expected {position: {x, y, z}, orientation: {x, y, z, w}} "
            f"(or translation/rotation), got {pose!r}"
        ) from exc
    if not np.all(np.isfinite(position)):
        raise TransformError(f"pose: position contains NaN or Inf: {position}")
    return transform_from_pq(position, quat)


def ros_pose_from_transform(T: ArrayLike) -> dict[str, dict[str, float]]:
    """A ``geometry_msgs/Pose``-shaped dict of ``T``."""
    p, q = pq_from_transform(T)
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def slerp(q0: ArrayLike, q1: ArrayLike, alpha: float) -> F64:
    """Spherical interpolation of unit quaternions ``(x, y, z, w)``, shortest path."""
    a = np.asarray(q0, dtype=np.float64)
    b = np.asarray(q1, dtype=np.float64)
    dot = float(a @ b)
    if dot < 0.0:
        b = -b
        dot = -dot
    if dot > 0.9995:
        out = a + alpha * (b - a)
        return np.asarray(out / np.linalg.norm(out), dtype=np.float64)
    theta = np.arccos(min(dot, 1.0))
    s = np.sin(theta)
    out = (np.sin((1.0 - alpha) * theta) / s) * a + (np.sin(alpha * theta) / s) * b
    return np.asarray(out, dtype=np.float64)


def interpolate_transform(T0: ArrayLike, T1: ArrayLike, alpha: float) -> F64:
    """Transform at fraction ``alpha`` in [0, 1] from ``T0`` to ``T1`` (lerp + slerp, as tf2)."""
    M0 = np.asarray(T0, dtype=np.float64)
    M1 = np.asarray(T1, dtype=np.float64)
    if alpha <= 0.0:
        return M0.copy()
    if alpha >= 1.0:
        return M1.copy()
    q = slerp(matrix_to_quaternion(M0[:3, :3]), matrix_to_quaternion(M1[:3, :3]), alpha)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(q)
    out[:3, 3] = (1.0 - alpha) * M0[:3, 3] + alpha * M1[:3, 3]
    return out


def yaw_of(T: ArrayLike) -> float:
    """Heading (rotation about map +z) of a transform's x axis, radians in (-pi, pi]."""
    M = np.asarray(T, dtype=np.float64)
    return float(np.arctan2(M[1, 0], M[0, 0]))


def transform_from_xyz_rpy(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> F64:
    """``T`` from a translation and fixed-axis roll, pitch, yaw (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    return transform_from_rt(R, (x, y, z))


# The optical frame (x right, y down, z forward) expressed in a body frame (x forward, y left, z up):
# REP-103's fixed rotation between ``camera_link`` and ``camera_optical``.
T_LINK_OPTICAL: F64 = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
