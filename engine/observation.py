"""Observations: one detected instance turned into map-frame geometry.

mask + depth + intrinsics + ``T_map_camera`` -> eroded mask -> flying pixels dropped -> the
object's own depth cluster -> back-projected -> map frame -> voxel-downsampled, bounded points
-> minimum-area footprint, height range, centroid, viewing distance/angle and a quality weight.
Everything works on the instance's bounding-box crop, so cost scales with the object, not the image.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.camera import CameraIntrinsics, check_depth_shape
from engine.detections import Detections
from engine.errors import InputError, ObservationRejected, RejectReason
from engine.footprint import Footprint
from engine.transforms import F64, as_transform

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class ObservationConfig:
    """Tuning of observation extraction; defaults suit a 640x480 RGB-D camera indoors."""

    erode_px: int = 3
    """Mask erosion radius in pixels at 640x480 (scaled with the image width): mask edges carry
    background and mixed depth."""
    flying_abs_m: float = 0.05
    flying_rel: float = 0.03
    """A pixel is "flying" when a valid 4-neighbour's depth differs by more than abs + rel * z."""
    cluster_gap_abs_m: float = 0.10
    cluster_gap_rel: float = 0.03
    """Sorted depths split into clusters at gaps larger than abs + rel * z; the largest cluster wins."""
    min_points: int = 30
    """Minimum supporting pixels after cleaning."""
    max_pixels: int = 800
    """Pixels sampled per instance (evenly strided) before back-projection."""
    voxel_m: float = 0.04
    """Voxel edge of the observation's points; equal to the registrar's so it can reuse the keys."""
    max_points: int = 400
    """Points kept per observation after voxel downsampling (evenly subsampled beyond)."""
    min_extent_m: float = 0.02
    """An observation whose footprint's long side is shorter than this is degenerate."""
    weight_far_m: float = 3.0
    """Beyond this distance the quality weight decays (depth noise grows with z^2)."""

    def __post_init__(self) -> None:
        if self.erode_px < 0 or self.min_points < 3 or self.max_pixels < self.min_points:
            raise InputError(f"invalid ObservationConfig: {self}")
        if self.voxel_m <= 0 or self.max_points < 3 or self.min_extent_m < 0:
            raise InputError(f"invalid ObservationConfig: {self}")


@dataclass(frozen=True, eq=False)
class Observation:
    """One instance seen in one frame, in the map frame.

    - ``points_map``: float32 (N, 3), metres, map frame, voxel-downsampled (N <= max_points).
    - ``centroid``: float64 (3,), mean of ``points_map``.
    - ``footprint``: minimum-area rectangle of the points' x-y.
    - ``z_min``, ``z_max``: height range of the points, metres (map z up).
    - ``distance_m``: camera centre to centroid; ``view_angle_rad``: angle between the optical axis
      and the ray to the centroid (NaN for both when there was no camera, e.g. imported points).
    - ``weight``: quality in (0, 1]: score, decayed with distance and off-axis angle.
    """

    class_name: str
    score: float
    stamp_ns: int
    points_map: F32
    centroid: F64
    footprint: Footprint
    z_min: float
    z_max: float
    distance_m: float = math.nan
    view_angle_rad: float = math.nan
    weight: float = 1.0
    detection_index: int = -1
    n_pixels: int = field(default=0)
    view_dir_xy: tuple[float, float] = (0.0, 0.0)
    """Unit vector (x, y) from the camera to the centroid; (0, 0) when there was no camera."""
    camera_xy: tuple[float, float] | None = None
    """Where the camera stood (map x, y); None when there was no camera."""
    voxel_m: float = 0.0
    voxel_keys: NDArray[np.int64] | None = None
    """Sorted unique voxel key of each point (see :func:`voxel_keys`), so fusion need not regroup."""

    @property
    def size(self) -> float:
        """Characteristic size (m): the footprint's long side, or the height if that is larger."""
        return max(self.footprint.length, self.z_max - self.z_min)


@dataclass(frozen=True)
class Rejection:
    """An instance that did not become an observation, and why."""

    detection_index: int
    class_name: str
    reason: RejectReason
    detail: str


def _check_frame(
    depth_m: F32, intrinsics: CameraIntrinsics, T_map_camera: ArrayLike, detections: Detections | None = None
) -> F64:
    if not isinstance(depth_m, np.ndarray) or depth_m.dtype != np.float32:
        raise InputError(f"depth_m must be decoded float32 metres (see engine.depth.decode_depth), got {type(depth_m)}")
    check_depth_shape(depth_m, intrinsics)
    if detections is not None and len(detections) and detections.masks.shape[1:] != depth_m.shape:
        raise InputError(f"masks are {detections.masks.shape[1:]} but depth is {depth_m.shape}")
    return as_transform(T_map_camera, "T_map_camera")


_K3 = np.ones((3, 3), np.uint8)


@functools.cache
def _kernel(radius: int) -> NDArray[np.uint8]:
    return np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)


def _flying(d: F32, cfg: ObservationConfig, step: int = 1) -> NDArray[np.bool_]:
    """Pixels whose depth jumps against a valid 8-neighbour (mixed foreground/background).

    On a grid sampled every ``step`` pixels the tolerance grows with ``step``: sloped surfaces
    change depth in proportion to the pixel distance, a flying pixel's jump does not.
    """
    hi = cv2.dilate(d, _K3)
    lo = cv2.erode(np.where(d > 0, d, np.float32(np.inf)), _K3)
    jump = np.maximum(hi - d, d - lo)
    return np.asarray(jump > (cfg.flying_abs_m + cfg.flying_rel * d) * step)


def _largest_depth_cluster(z: F32, cfg: ObservationConfig) -> tuple[float, float]:
    """``[lo, hi]`` depth bounds of the most populated gap-separated cluster (nearest on ties)."""
    zs = np.sort(z)
    gaps = np.flatnonzero(np.diff(zs) > cfg.cluster_gap_abs_m + cfg.cluster_gap_rel * zs[:-1])
    if gaps.size == 0:
        return float(zs[0]), float(zs[-1])
    starts = np.concatenate(([0], gaps + 1))
    ends = np.concatenate((gaps, [len(zs) - 1]))
    k = int(np.argmax(ends - starts))
    return float(zs[starts[k]]), float(zs[ends[k]])


def group_by_key(
    keys: NDArray[np.int64], values: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Sorted unique keys, per-key sums of ``values`` (N, C) and per-key counts.

    A sort and one ``reduceat``: cheaper than ``np.unique(return_inverse=True)`` + bincounts.
    """
    order = np.argsort(keys)
    sk = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], sk[1:] != sk[:-1])))
    sums = np.add.reduceat(values[order], starts, axis=0)
    counts = np.diff(np.append(starts, len(sk))).astype(np.float64)
    return sk[starts], sums, counts


def _voxelise(P: F64, voxel_m: float, max_points: int) -> tuple[F32, NDArray[np.int64]]:
    """Mean point per occupied voxel (edge ``voxel_m``), at most ``max_points`` evenly chosen, with keys."""
    if len(P) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    keys, sums, counts = group_by_key(voxel_keys(P, voxel_m), P)
    out = sums / counts[:, None]
    if len(out) > max_points:
        take = np.linspace(0, len(out) - 1, max_points).astype(np.intp)
        out, keys = out[take], keys[take]
    return out.astype(np.float32), keys


_KEY_OFFSET = 1 << 20  # voxel indices in [-2^20, 2^20): +-42 km at 4 cm, +-31 km at 3 cm


def voxel_keys(points: NDArray[np.floating[Any]], voxel_m: float) -> NDArray[np.int64]:
    """One int64 key per point (N, 3) for its voxel of edge ``voxel_m``."""
    idx = np.floor(points * (1.0 / voxel_m)).astype(np.int64) + _KEY_OFFSET
    keys: NDArray[np.int64] = (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]
    return keys


def observation_from_points(
    class_name: str,
    points_map: ArrayLike,
    stamp_ns: int,
    score: float = 1.0,
    camera_T_map: F64 | None = None,
    config: ObservationConfig = ObservationConfig(),
    detection_index: int = -1,
    n_pixels: int = 0,
) -> Observation:
    """An observation from map-frame points (N, 3) already cleaned of background.

    ``camera_T_map`` here is ``T_map_camera`` of the view (for distance, angle and weight); omit
    it for points from another system. Raises :class:`ObservationRejected` on degenerate input.
    """
    P = np.asarray(points_map, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"points_map: expected shape (N, 3), got {P.shape}")
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) == 0:
        raise ObservationRejected(RejectReason.TOO_FEW_POINTS, "no finite points")
    return _observation(class_name, P, stamp_ns, score, camera_T_map, config, detection_index, n_pixels)


def _observation(
    class_name: str,
    P: F64,
    stamp_ns: int,
    score: float,
    camera_T_map: F64 | None,
    config: ObservationConfig,
    detection_index: int,
    n_pixels: int,
) -> Observation:
    pts, keys = _voxelise(P, config.voxel_m, config.max_points)
    footprint = Footprint.from_points_xy(pts[:, :2])
    if footprint.length < config.min_extent_m:
        raise ObservationRejected(
            RejectReason.DEGENERATE_EXTENT,
            f"footprint {footprint.length:.3f} m < {config.min_extent_m} m from {len(P)} points",
        )
    centroid = pts.astype(np.float64).sum(axis=0) / len(pts)
    distance = angle = math.nan
    weight = float(score)
    view_dir = (0.0, 0.0)
    camera_xy = None
    if camera_T_map is not None:
        camera_xy = (float(camera_T_map[0, 3]), float(camera_T_map[1, 3]))
        ray = centroid - camera_T_map[:3, 3]
        flat = math.hypot(float(ray[0]), float(ray[1]))
        if flat > 1e-9:
            view_dir = (float(ray[0]) / flat, float(ray[1]) / flat)
        distance = float(np.linalg.norm(ray))
        axis = camera_T_map[:3, 2]
        angle = float(math.acos(max(-1.0, min(1.0, float(ray @ axis) / max(distance, 1e-9)))))
        decay = math.exp(-max(0.0, distance - config.weight_far_m) / config.weight_far_m)
        weight = float(score) * decay * max(math.cos(angle), 0.25)
    return Observation(
        class_name=class_name,
        score=float(score),
        stamp_ns=stamp_ns,
        points_map=pts,
        centroid=centroid,
        footprint=footprint,
        z_min=float(pts[:, 2].min()),
        z_max=float(pts[:, 2].max()),
        distance_m=distance,
        view_angle_rad=angle,
        weight=max(weight, 1e-3),
        detection_index=detection_index,
        n_pixels=n_pixels,
        view_dir_xy=view_dir,
        camera_xy=camera_xy,
        voxel_m=config.voxel_m,
        voxel_keys=keys,
    )


def _grid(
    mask: NDArray[np.bool_], box_xyxy: ArrayLike | None, H: int, W: int, config: ObservationConfig
) -> tuple[int, int, int, int, int]:
    """``(step, x0, y0, x1, y1)``: the pixel grid an instance is read on.

    Large instances are sampled on a regular pixel grid (stride ``step``) so that every stage of extraction
    costs O(max_pixels), not O(mask area); one grid cell of context around the box lets the flying-pixel test
    see the neighbours outside it."""
    if mask.shape != (H, W):
        raise InputError(f"mask shape {mask.shape} differs from depth shape {(H, W)}")
    if box_xyxy is None:
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        x0, y0, x1, y1 = x, y, x + w, y + h
    else:
        b = np.asarray(box_xyxy, dtype=np.float64).reshape(4)
        x0, y0 = max(math.floor(b[0]), 0), max(math.floor(b[1]), 0)
        x1, y1 = min(math.ceil(b[2]), W), min(math.ceil(b[3]), H)
    if x1 <= x0 or y1 <= y0:
        raise ObservationRejected(RejectReason.EMPTY_MASK, "empty box")
    step = max(1, math.isqrt(((x1 - x0) * (y1 - y0)) // (2 * config.max_pixels)))
    return step, max(x0 - step, 0), max(y0 - step, 0), min(x1 + step, W), min(y1 + step, H)


def observe_instance(
    mask: NDArray[np.bool_],
    box_xyxy: ArrayLike | None,
    class_name: str,
    score: float,
    depth_m: F32,
    intrinsics: CameraIntrinsics,
    T_map_camera: F64,
    stamp_ns: int,
    config: ObservationConfig = ObservationConfig(),
    detection_index: int = -1,
) -> Observation:
    """One instance mask (H, W) bool -> :class:`Observation`, or :class:`ObservationRejected`.

    ``depth_m`` is decoded float32 metres (0 = no reading); ``T_map_camera`` a validated 4x4.
    """
    H, W = depth_m.shape
    step, cx0, cy0, cx1, cy1 = _grid(mask, box_xyxy, H, W, config)
    m = mask[cy0:cy1:step, cx0:cx1:step]
    n_mask = int(np.count_nonzero(m))
    if n_mask == 0:
        raise ObservationRejected(RejectReason.EMPTY_MASK, "mask has no pixels")
    # erode_px is set for a 640-pixel-wide image; on a coarse grid the flying-pixel test strips the rim
    r = max(1, round(config.erode_px * W / 640)) // step if config.erode_px > 0 else 0
    if r > 0:
        eroded = cv2.erode(m.view(np.uint8), _kernel(r), borderValue=0).view(bool)
        if np.count_nonzero(eroded) >= config.min_points:
            m = eroded
    d = depth_m[cy0:cy1:step, cx0:cx1:step]
    sel = m & (d > 0)
    if not sel.any():
        raise ObservationRejected(RejectReason.NO_VALID_DEPTH, f"none of {n_mask} mask pixels has depth")
    sel &= ~_flying(d, config, step)
    vs, us = np.nonzero(sel)
    if len(vs) < config.min_points:
        raise ObservationRejected(
            RejectReason.TOO_FEW_POINTS, f"{len(vs)} valid pixels after cleaning < {config.min_points}"
        )
    if len(vs) > config.max_pixels:
        take = np.linspace(0, len(vs) - 1, config.max_pixels).astype(np.intp)
        vs, us = vs[take], us[take]
    z = d[vs, us]
    lo, hi = _largest_depth_cluster(z, config)
    keep = (z >= lo) & (z <= hi)
    n_keep = int(np.count_nonzero(keep))
    if n_keep < config.min_points:
        raise ObservationRejected(RejectReason.TOO_FEW_POINTS, f"{n_keep} pixels in the object's depth cluster")
    vs = vs[keep] * step + cy0
    us = us[keep] * step + cx0
    z64 = z[keep].astype(np.float64)
    xn, yn = intrinsics.ray_maps()
    pc = np.empty((len(z64), 3))
    pc[:, 0] = xn[vs, us] * z64
    pc[:, 1] = yn[vs, us] * z64
    pc[:, 2] = z64
    pm = pc @ T_map_camera[:3, :3].T + T_map_camera[:3, 3]
    return _observation(class_name, pm, stamp_ns, score, T_map_camera, config, detection_index, n_keep)


def extract_observations(
    detections: Detections,
    depth_m: F32,
    intrinsics: CameraIntrinsics,
    T_map_camera: ArrayLike,
    stamp_ns: int,
    config: ObservationConfig = ObservationConfig(),
) -> tuple[list[Observation], list[Rejection]]:
    """Every detection of one frame -> observations, plus a counted reason for each rejected one."""
    T = _check_frame(depth_m, intrinsics, T_map_camera, detections)
    observations: list[Observation] = []
    rejections: list[Rejection] = []
    for i in range(len(detections)):
        name = detections.class_names[i]
        try:
            observations.append(
                observe_instance(
                    detections.masks[i],
                    detections.xyxy[i],
                    name,
                    float(detections.scores[i]),
                    depth_m,
                    intrinsics,
                    T,
                    stamp_ns,
                    config,
                    i,
                )
            )
        except ObservationRejected as exc:
            rejections.append(Rejection(i, name, exc.reason, exc.detail))
    return observations, rejections


class WeakDetection:
    """A detection below its class's threshold (the registrar's weak evidence), its observation extracted only
    when asked.

    ``centre_xy`` and ``radius_m`` bound, in the map's x-y, every point its observation can hold: the points come
    from the instance's grid pixels that have depth, so they lie in the frustum slab spanned by the grid's rays and
    those pixels' depth range, whose eight corners the disc contains. The registrar extracts the observation only for a
    detection whose disc comes near a track of its class, and most weak detections in clutter come near none.
    """

    __slots__ = ("_done", "_make", "_obs", "centre_xy", "class_name", "radius_m", "score")

    def __init__(
        self,
        class_name: str,
        score: float,
        centre_xy: tuple[float, float],
        radius_m: float,
        make: Callable[[], Observation],
    ) -> None:
        self.class_name = class_name
        self.score = score
        self.centre_xy = centre_xy
        self.radius_m = radius_m
        self._make: Callable[[], Observation] | None = make
        self._obs: Observation | None = None
        self._done = False

    def observation(self) -> Observation | None:
        """The observation (extracted once), or None where extraction rejects the instance."""
        if not self._done:
            self._done = True
            make, self._make = self._make, None
            try:
                self._obs = make() if make is not None else None
            except ObservationRejected:
                self._obs = None
        return self._obs


def weak_detections(
    detections: Detections,
    depth_m: F32,
    intrinsics: CameraIntrinsics,
    T_map_camera: ArrayLike,
    stamp_ns: int,
    config: ObservationConfig = ObservationConfig(),
) -> list[WeakDetection]:
    """Every detection of one frame as a :class:`WeakDetection` (those without a pixel with depth dropped: their
    extraction would reject them)."""
    T = _check_frame(depth_m, intrinsics, T_map_camera, detections)
    H, W = depth_m.shape
    xn, yn = intrinsics.ray_maps()
    found: list[tuple[int, int, int, int, int, int, float, float]] = []  # i, step, grid corners, depth range
    for i in range(len(detections)):
        mask = detections.masks[i]
        try:
            step, cx0, cy0, cx1, cy1 = _grid(mask, detections.xyxy[i], H, W, config)
        except ObservationRejected:
            continue
        d = depth_m[cy0:cy1:step, cx0:cx1:step]
        z = d[mask[cy0:cy1:step, cx0:cx1:step] & (d > 0)]
        if z.size:
            last_x, last_y = cx0 + (cx1 - 1 - cx0) // step * step, cy0 + (cy1 - 1 - cy0) // step * step
            found.append((i, step, cx0, cy0, last_x, last_y, float(z.min()), float(z.max())))
    if not found:
        return []
    g = np.asarray(found, np.float64)
    idx, u0, v0, u1, v1 = (g[:, k].astype(np.intp) for k in (0, 2, 3, 4, 5))
    if intrinsics.has_distortion:  # the grid's own rays (distortion bends them)
        ranges = []
        for _i, step, x0, y0, x1, y1, _zlo, _zhi in found:
            x, y = xn[y0:y1 + 1:step, x0:x1 + 1:step], yn[y0:y1 + 1:step, x0:x1 + 1:step]
            ranges.append((x.min(), x.max(), y.min(), y.max()))
        xa, xb, ya, yb = np.asarray(ranges, np.float64).T
    else:  # a pinhole's x/z depends on the column only, y/z on the row: the grid's corner pixels bound it
        xa, xb = xn[0, u0].astype(np.float64), xn[0, u1].astype(np.float64)
        ya, yb = yn[v0, 0].astype(np.float64), yn[v1, 0].astype(np.float64)
    # the frustum slab's 8 corners per detection: (x/z, y/z) at the grid's corners, at the nearest and farthest depth
    ray = np.stack([np.stack([xa, ya]), np.stack([xb, ya]), np.stack([xa, yb]), np.stack([xb, yb])])  # (4, 2, N)
    rays = np.concatenate([ray, np.ones((4, 1, len(found)))], axis=1)  # (4, 3, N)
    corners = np.concatenate([rays * g[:, 6], rays * g[:, 7]])  # (8, 3, N)
    pts = np.einsum("ij,kjn->kin", T[:3, :3], corners) + T[:3, 3][None, :, None]
    xy = pts[:, :2, :]
    c = xy.mean(axis=0)  # (2, N)
    r = np.sqrt(((xy - c[None]) ** 2).sum(axis=1)).max(axis=0)
    bad = ~(np.isfinite(r) & np.isfinite(c).all(axis=0))
    r[bad] = np.inf  # no bound (a ray or depth not finite): such a detection is always extracted
    c[:, bad] = 0.0
    out: list[WeakDetection] = []
    for k, i in enumerate(idx.tolist()):
        mask, box = detections.masks[i], detections.xyxy[i]
        name, score = detections.class_names[i], float(detections.scores[i])

        def make(mask: NDArray[np.bool_] = mask, box: Any = box, name: str = name, score: float = score,
                 i: int = i) -> Observation:  # fmt: skip
            return observe_instance(mask, box, name, score, depth_m, intrinsics, T, stamp_ns, config, i)

        out.append(WeakDetection(name, score, (float(c[0, k]), float(c[1, k])), float(r[k]), make))
    return out
