"""Pinhole camera intrinsics, back-projection, projection and depth-aware visibility.

Pixels are ``(u, v)`` = (column, row), origin at the top-left pixel's centre; camera-frame points
are in the optical frame (x right, y down, z forward, OpenCV / REP-103 ``*_optical_frame``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.errors import CalibrationError, InputError

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "equidistant", "none", "")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one camera at one resolution.

    ``fx, fy, cx, cy`` in pixels; ``distortion`` the ROS ``D`` vector for ``distortion_model``
    (all zeros or empty = no distortion).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"
    _cache: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(values)):
            raise CalibrationError(
                f"intrinsics contain NaN or Inf: fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}"
            )
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(
                f"focal lengths must be positive (uncalibrated camera?), got fx={self.fx} fy={self.fy}"
            )
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise CalibrationError(
                f"principal point ({self.cx}, {self.cy}) lies outside the {self.width}x{self.height} image"
            )
        if self.distortion_model not in _DISTORTION_MODELS:
            raise CalibrationError(
                f"distortion_model {self.distortion_model!r} unsupported; expected one of {list(_DISTORTION_MODELS)}"
            )
        if not all(np.isfinite(self.distortion)):
            raise CalibrationError("distortion coefficients contain NaN or Inf")

    @classmethod
    def from_camera_info(cls, info: Mapping[str, Any]) -> CameraIntrinsics:
        """From a ``sensor_msgs/CameraInfo``-shaped dict (``k``, ``d``, ``width``, ``height``, ``distortion_model``).

        Upper-case ROS 1 names (``K``, ``D``) are accepted too. ``k`` is row-major 3x3.
        """
        try:
            k = [float(x) for x in (info["k"] if "k" in info else info["K"])]
            d = [float(x) for x in info.get("d", info.get("D", ())) or ()]
            width = int(info["width"])
            height = int(info["height"])
            model = str(info.get("distortion_model", "plumb_bob") or "plumb_bob")
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"CameraInfo needs k (9 numbers), width, height; got keys {sorted(info)}") from exc
        if len(k) != 9:
            raise CalibrationError(f"CameraInfo.k must have 9 elements, got {len(k)}")
        if k[0] == 0.0:
            raise CalibrationError("CameraInfo.k[0] == 0: the camera is uncalibrated")
        if abs(k[1]) > 1e-9 or k[3] != 0.0 or k[6] != 0.0 or k[7] != 0.0 or k[8] != 1.0:
            raise CalibrationError(f"CameraInfo.k is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]: {k}")
        return cls(k[0], k[4], k[2], k[5], width, height, tuple(d), model)

    @classmethod
    def from_open3d_json(cls, source: str | os.PathLike[str] | Mapping[str, Any]) -> CameraIntrinsics:
        """From Open3D's ``PinholeCameraIntrinsic`` JSON (``intrinsic_matrix`` column-major 3x3)."""
        if isinstance(source, Mapping):
            data: Mapping[str, Any] = source
        else:
            try:
                data = json.loads(Path(source).read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise CalibrationError(f"cannot read Open3D intrinsics {source}: {exc}") from exc
        try:
            m = [float(x) for x in data["intrinsic_matrix"]]
            width, height = int(data["width"]), int(data["height"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError("Open3D intrinsics need width, height, intrinsic_matrix (9 numbers)") from exc
        if len(m) != 9:
            raise CalibrationError(f"intrinsic_matrix must have 9 elements, got {len(m)}")
        K_row_major = np.asarray(m).reshape(3, 3).T.reshape(-1)
        return cls.from_camera_info({"k": K_row_major.tolist(), "width": width, "height": height, "d": []})

    def to_camera_info(self) -> dict[str, Any]:
        """A ``sensor_msgs/CameraInfo``-shaped dict (the fields the engine uses, plus ``p`` and ``r``)."""
        return {
            "width": self.width,
            "height": self.height,
            "distortion_model": self.distortion_model or "plumb_bob",
            "d": list(self.distortion) or [0.0] * 5,
            "k": [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0],
            "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "p": [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        }

    @property
    def K(self) -> F64:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0.0 for c in self.distortion)

    def ray_maps(self) -> tuple[F32, F32]:
        """Per-pixel normalised coordinates ``(x/z, y/z)``, each float32 (height, width), undistorted."""
        cached = self._cache.get("rays")
        if cached is not None:
            return cached  # type: ignore[no-any-return]
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        xn = (u - self.cx) / self.fx
        yn = (v - self.cy) / self.fy
        if self.has_distortion:
            xn, yn = self._undistort(xn, yn)
        rays = (xn.astype(np.float32), yn.astype(np.float32))
        self._cache["rays"] = rays
        return rays

    def _coeffs(self) -> list[float]:
        return list(self.distortion) + [0.0] * (8 - len(self.distortion))

    def _distort(self, xn: F64, yn: F64) -> tuple[F64, F64]:
        """Normalised undistorted -> distorted coordinates (plumb_bob / rational_polynomial / equidistant)."""
        k = self._coeffs()
        if self.distortion_model == "equidistant":
            r = np.hypot(xn, yn)
            th = np.arctan(r)
            th_d = th * (1 + k[0] * th**2 + k[1] * th**4 + k[2] * th**6 + k[3] * th**8)
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 1e-12, th_d / r, 1.0)
            return xn * scale, yn * scale
        k1, k2, p1, p2, k3, k4, k5, k6 = k[:8]
        r2 = xn * xn + yn * yn
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def _undistort(self, xd: F64, yd: F64, iterations: int = 30) -> tuple[F64, F64]:
        """Inverse of :meth:`_distort` by fixed-point iteration (converges for real lenses)."""
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            ex, ey = self._distort(x, y)
            x = x + (xd - ex)
            y = y + (yd - ey)
        return x, y

    def backproject(self, u: ArrayLike, v: ArrayLike, z: ArrayLike) -> F64:
        """Camera-frame points (N, 3) of integer pixels ``(u, v)`` at planar depth ``z`` (metres)."""
        uu = np.asarray(u, dtype=np.intp).reshape(-1)
        vv = np.asarray(v, dtype=np.intp).reshape(-1)
        zz = np.asarray(z, dtype=np.float64).reshape(-1)
        if not (uu.shape == vv.shape == zz.shape):
            raise InputError(f"u, v, z must have the same length, got {uu.shape}, {vv.shape}, {zz.shape}")
        if uu.size and (uu.min() < 0 or uu.max() >= self.width or vv.min() < 0 or vv.max() >= self.height):
            raise InputError(f"pixels outside the {self.width}x{self.height} image")
        xn, yn = self.ray_maps()
        return np.stack([xn[vv, uu] * zz, yn[vv, uu] * zz, zz], axis=1)

    def backproject_image(self, depth_m: F32, stride: int = 1) -> F64:
        """Camera-frame points (N, 3) of every valid (non-zero) pixel of a decoded depth image."""
        check_depth_shape(depth_m, self)
        xn, yn = self.ray_maps()
        d = depth_m[::stride, ::stride]
        valid = d > 0
        z = d[valid].astype(np.float64)
        return np.stack([xn[::stride, ::stride][valid] * z, yn[::stride, ::stride][valid] * z, z], axis=1)

    def project(self, points_camera: ArrayLike) -> tuple[F64, F64, F64]:
        """Pixel coordinates ``(u, v)`` (float) and depth ``z`` of camera-frame points (N, 3).

        Distortion is applied when the model has any. Points with ``z <= 0`` get NaN pixels.
        """
        P = np.asarray(points_camera, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise InputError(f"points_camera: expected shape (N, 3), got {P.shape}")
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 0, P[:, 0] / z, np.nan)
            yn = np.where(z > 0, P[:, 1] / z, np.nan)
        if self.has_distortion:
            xn, yn = self._distort(xn, yn)
        return self.fx * xn + self.cx, self.fy * yn + self.cy, z

    def visible(
        self,
        points_camera: ArrayLike,
        depth_m: F32 | None,
        min_range_m: float = 0.3,
        max_range_m: float = 6.0,
        occlusion_tol_m: float = 0.15,
        margin_px: int = 8,
    ) -> NDArray[np.bool_]:
        """Which camera-frame points the camera should see now, (N,) bool.

        A point is visible when it is in front of the camera within ``[min_range_m, max_range_m]``,
        projects inside the image with ``margin_px`` to spare, and -- if ``depth_m`` is given -- the
        depth image has a reading there that is not nearer than ``z - occlusion_tol_m`` (nothing in
        front of it). A pixel with no reading makes the point not visible: unknown is not evidence.
        """
        u, v, z = self.project(points_camera)
        with np.errstate(invalid="ignore"):
            ok = (
                (z >= min_range_m)
                & (z <= max_range_m)
                & (u >= margin_px)
                & (u < self.width - margin_px)
                & (v >= margin_px)
                & (v < self.height - margin_px)
            )
        if depth_m is None or not ok.any():
            return np.asarray(ok, dtype=bool)
        check_depth_shape(depth_m, self)
        idx = np.flatnonzero(ok)
        ui = np.rint(u[idx]).astype(np.intp)
        vi = np.rint(v[idx]).astype(np.intp)
        measured = depth_m[vi, ui]
        ok[idx] = (measured > 0) & (measured >= z[idx] - occlusion_tol_m)
        return np.asarray(ok, dtype=bool)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera at ``factor`` times the resolution (e.g. 0.5 for 320x240 from 640x480)."""
        return CameraIntrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            round(self.width * factor),
            round(self.height * factor),
            self.distortion,
            self.distortion_model,
        )

    @staticmethod
    def from_fov(width: int, height: int, hfov_rad: float) -> CameraIntrinsics:
        """An ideal pinhole camera with square pixels and the given horizontal field of view."""
        fx = (width / 2.0) / np.tan(hfov_rad / 2.0)
        return CameraIntrinsics(float(fx), float(fx), (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def check_depth_shape(depth_m: NDArray[Any], intrinsics: CameraIntrinsics) -> None:
    """Refuse a decoded depth image whose size differs from the intrinsics'."""
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise InputError(
            f"depth image is {depth_m.shape[1] if depth_m.ndim > 1 else '?'}x{depth_m.shape[0]} "
            f"(shape {depth_m.shape}) but the camera is {intrinsics.width}x{intrinsics.height}"
        )
