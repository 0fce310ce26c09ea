"""Instance labels from the map: a landmark's 3D box rendered into a posed RGB-D frame and cut by its depth image.

For each pixel the camera ray is intersected with the box (slab test in the box's own frame): the ray enters at
planar depth ``t_near`` and leaves at ``t_far``. Where the depth image has a reading ``d``:

- ``t_near - margin <= d <= t_far + margin``: the surface seen there lies in the box, so it is the object;
- ``d < t_near - margin``: something in front hides the box there (occluded);
- ``d > t_far + margin``: the camera sees past the box (an open part of the object, a bench between its legs).

The mask is the first kind, without the floor (map ``z`` below ``floor_m``) and without specks (opened with a
3x3 kernel, pieces under ``min_piece`` of the mask dropped). An instance is skipped when its box leaves the image
by more than ``max_truncated``, when more than ``1 - min_visible`` of its readable silhouette is hidden, or when
fewer than ``min_pixels`` pixels remain. Pure numpy and OpenCV; the box comes from the caller (a landmark).

:func:`write_dataset` labels a recording's frames and writes an Ultralytics YOLO-seg folder (the layout
``engine.detect.dataset`` checks), a manifest and a contact sheet for the operator to look over.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics, check_depth_shape
from engine.classes import CLASSES
from engine.detect.dataset import mask_polygon
from engine.errors import InputError
from engine.footprint import Footprint
from engine.transforms import F64


@dataclass(frozen=True)
class LabelBox:
    """What to label: a landmark's box on the map (map frame, metres)."""

    landmark_id: int
    class_name: str
    footprint: Footprint
    z_min: float
    z_max: float


@dataclass(frozen=True)
class LabelConfig:
    margin_m: float = 0.12
    """Depth tolerance in front of the box's near faces: pose and depth noise, a box fitted a little tight."""
    far_m: float = 0.04
    """Depth tolerance behind the box's far faces (tighter keeps a wall behind a wall-mounted object out)."""
    range_k: float = 0.003
    """The near tolerance grows by ``range_k * depth**2`` (metres), the far one by a third of that: depth noise
    grows with the square of range (on buildings 6 and 7, labels from the true boxes: recall 0.911 -> 0.927,
    median IoU 0.828 -> 0.809)."""
    floor_m: float = 0.03
    """Pixels whose surface lies below this height (map z) are floor, never the object."""
    min_pixels: int = 150
    """An instance needs this many mask pixels (as the simulator's training export)."""
    max_truncated: float = 0.5
    """Skip an instance whose box silhouette lies more than this fraction outside the image."""
    min_visible: float = 0.5
    """Skip an instance when less than this fraction of its silhouette (where depth reads) is unoccluded."""
    min_piece: float = 0.05
    """Mask pieces smaller than this fraction of the mask are specks, dropped."""


@dataclass(frozen=True, eq=False)
class InstanceLabel:
    """One labelled instance in one frame. ``visibility``: unoccluded fraction of the box silhouette where depth
    reads; ``truncation``: fraction of the silhouette outside the image; ``fill``: mask pixels over the
    silhouette's pixels in the image (low for objects with open parts)."""

    landmark_id: int
    class_name: str
    mask: NDArray[np.bool_]
    pixels: int
    visibility: float
    truncation: float
    fill: float
    skipped: str = ""
    """Why this instance is not a label ("" when it is one): behind (the camera is beside or in the box),
    no_depth (too few depth readings on it), truncated, occluded, tiny."""


def _box_frame(box: LabelBox) -> tuple[F64, F64, F64]:
    """The box's centre (3,), rotation map<-box (3, 3) and half extents (3,)."""
    fp = box.footprint
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([fp.cx, fp.cy, (box.z_min + box.z_max) / 2])
    half = np.array([fp.length / 2, fp.width / 2, (box.z_max - box.z_min) / 2])
    return centre, R, half


def _corners_camera(box: LabelBox, T_camera_map: F64) -> F64:
    centre, R, half = _box_frame(box)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    pts = centre + (signs * half) @ R.T
    out: F64 = pts @ T_camera_map[:3, :3].T + T_camera_map[:3, 3]
    return out


def _slab(
    xn: NDArray[np.float64], yn: NDArray[np.float64], box: LabelBox, T_map_camera: F64
) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """Ray-box intersection for rays ``(xn, yn, 1)`` (camera frame): hit, t_near, t_far (planar depth)."""
    centre, R, half = _box_frame(box)
    Rb = R.T @ T_map_camera[:3, :3]  # camera -> box axes
    o = R.T @ (T_map_camera[:3, 3] - centre)
    d = np.stack([xn, yn, np.ones_like(xn)], axis=-1) @ Rb.T
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    lo = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
    hi = np.nan_to_num(np.maximum(t1, t2), nan=np.inf)
    t_near = lo.max(axis=-1)
    t_far = hi.min(axis=-1)
    hit = (t_far >= np.maximum(t_near, 0.0)) & np.isfinite(t_far)
    return hit, np.maximum(t_near, 0.0), t_far


def label_box(
    box: LabelBox,
    intrinsics: CameraIntrinsics,
    T_map_camera: F64,
    depth_m: NDArray[np.float32],
    config: LabelConfig = LabelConfig(),
) -> InstanceLabel | None:
    """The instance label of ``box`` in one frame, or None where the box is not in view at all. A label that
    is skipped comes back with ``skipped`` set and its (partial) mask, so callers can count why."""
    check_depth_shape(depth_m, intrinsics)
    W, H = intrinsics.width, intrinsics.height
    T_camera_map: F64 = np.linalg.inv(T_map_camera).astype(np.float64)
    cam = _corners_camera(box, T_camera_map)
    if (cam[:, 2] <= 0.05).all():
        return None
    empty = np.zeros((H, W), bool)
    if (cam[:, 2] <= 0.05).any():  # the camera is beside or inside the box: no whole view of it
        return InstanceLabel(box.landmark_id, box.class_name, empty, 0, 0.0, 1.0, 0.0, "behind")
    # The whole silhouette's area: every corner is in front, so it is the hull of the projected corners (pinhole).
    pin = np.stack([intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx,
                    intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy], axis=1).astype(np.float32)  # fmt: skip
    total = float(cv2.contourArea(cv2.convexHull(pin)))
    u, v, _ = intrinsics.project(cam)
    bow = 0.05 * max(float(u.max() - u.min()), float(v.max() - v.min())) + 2  # edges a lens bows outward
    u0, u1 = math.floor(u.min() - bow), math.ceil(u.max() + bow) + 1
    v0, v1 = math.floor(v.min() - bow), math.ceil(v.max() + bow) + 1
    if u0 >= W or v0 >= H or u1 <= 0 or v1 <= 0 or total <= 0:
        return None
    # Inside the image: the camera's own (undistorted) rays.
    iu0, iu1, iv0, iv1 = max(int(u0), 0), min(int(u1), W), max(int(v0), 0), min(int(v1), H)
    xn_map, yn_map = intrinsics.ray_maps()
    xn = xn_map[iv0:iv1, iu0:iu1].astype(np.float64)
    yn = yn_map[iv0:iv1, iu0:iu1].astype(np.float64)
    hit, t_near, t_far = _slab(xn, yn, box, T_map_camera)
    inside = int(np.count_nonzero(hit))
    truncation = max(0.0, 1.0 - inside / total)
    if inside == 0:
        return None
    d = depth_m[iv0:iv1, iu0:iu1].astype(np.float64)
    reads = hit & (d > 0)
    grow = config.range_k * t_near * t_near
    occluded = reads & (d < t_near - config.margin_m - grow)
    obj = reads & (d >= t_near - config.margin_m - grow) & (d <= t_far + config.far_m + grow / 3)
    if obj.any():  # no floor: the surface's height in the map
        z = T_map_camera[2, 0] * xn * d + T_map_camera[2, 1] * yn * d + T_map_camera[2, 2] * d + T_map_camera[2, 3]
        obj &= z >= config.floor_m
    n_reads = int(np.count_nonzero(reads))
    visibility = 1.0 - int(np.count_nonzero(occluded)) / n_reads if n_reads else 0.0
    piece = _clean(obj, config.min_piece)
    mask = empty
    mask[iv0:iv1, iu0:iu1] = piece
    pixels = int(np.count_nonzero(piece))
    fill = pixels / inside
    skipped = ""
    if n_reads < config.min_pixels:
        skipped = "no_depth"
    elif truncation > config.max_truncated:
        skipped = "truncated"
    elif visibility < config.min_visible:
        skipped = "occluded"
    elif pixels < config.min_pixels:
        skipped = "tiny"
    return InstanceLabel(box.landmark_id, box.class_name, mask, pixels, visibility, truncation, fill, skipped)


def _clean(mask: NDArray[np.bool_], min_piece: float) -> NDArray[np.bool_]:
    """``mask`` opened with a 3x3 kernel, pieces under ``min_piece`` of it dropped."""
    if not mask.any():
        return mask
    opened = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= min_piece * areas.sum()) + 1
    return np.isin(labels, keep)


def label_frame(
    boxes: list[LabelBox],
    intrinsics: CameraIntrinsics,
    T_map_camera: F64,
    depth_m: NDArray[np.float32],
    config: LabelConfig = LabelConfig(),
) -> list[InstanceLabel]:
    """Every box in view of one frame, labelled or skipped (``InstanceLabel.skipped``). Where two labels claim a
    pixel (boxes that touch or overlap), the smaller label keeps it: a bin in front of a wall-mounted cabinet's
    box keeps its own pixels."""
    out = [lb for b in boxes if (lb := label_box(b, intrinsics, T_map_camera, depth_m, config)) is not None]
    taken = np.zeros(depth_m.shape, bool)
    kept: list[InstanceLabel] = []
    for lb in sorted(out, key=lambda lb: lb.pixels):
        if lb.skipped:
            kept.append(lb)
            continue
        mask = lb.mask & ~taken
        taken |= mask
        n = int(np.count_nonzero(mask))
        kept.append(
            InstanceLabel(
                lb.landmark_id,
                lb.class_name,
                mask,
                n,
                lb.visibility,
                lb.truncation,
                lb.fill * n / max(lb.pixels, 1),
                "" if n >= config.min_pixels else "tiny",
            )
        )
    return kept


@dataclass(frozen=True, eq=False)
class PosedFrame:
    """One recorded frame: RGB colour (H, W, 3), planar depth in metres (0: no reading), the camera's pose in
    the map at the frame's stamp, and the camera."""

    index: int
    stamp_ns: int
    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    T_map_camera: F64
    intrinsics: CameraIntrinsics


SHEET_TILES = 36
TILES_PER_LANDMARK = 3
TILE_PX = 160


def write_dataset(
    frames: Iterable[PosedFrame],
    n_frames: int,
    boxes: list[LabelBox],
    out_dir: str | Path,
    every: int = 5,
    val_fraction: float = 0.2,
    config: LabelConfig = LabelConfig(),
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Label every ``every``-th of ``n_frames`` frames and write a YOLO-seg dataset to ``out_dir``: the last
    ``val_fraction`` of the recording (another part of the route) is ``val``, the rest ``train``. Frames without a
    label are kept (the detector also learns where nothing is). Returns the manifest (``manifest.json``)."""
    if every < 1:
        raise InputError(f"every must be at least 1, got {every}")
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if not boxes:
        raise InputError("no landmarks to label with: verify (or confirm) some on the map first")
    out = Path(out_dir)
    if (out / "data.yaml").exists():
        raise InputError(f"{out} already holds a dataset; choose another --out")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} is a file; --out names a folder to write")
    if out.exists() and any(out.iterdir()):
        raise InputError(f"{out} is not empty (an interrupted run?); choose another --out or empty it")
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    first_val = n_frames - round(n_frames * val_fraction) if val_fraction > 0 else n_frames
    manifest: dict[str, Any] = {
        "format": "semmap-autolabel",
        "version": 1,
        "every": every,
        "config": dataclasses.asdict(config),
        "landmarks": len(boxes),
        "images": {"train": 0, "val": 0},
        "instances": dict.fromkeys(CLASSES, 0),
        "skipped": {},
        "frames": [],
    }
    tiles: dict[int, list[tuple[float, int, NDArray[np.uint8]]]] = {}  # per landmark: its best few
    seen = 0
    for f in frames:
        seen += 1
        if progress is not None:
            progress(seen, n_frames)
        if f.index % every:
            continue
        split = "val" if f.index >= first_val else "train"
        if f.color.shape[:2] != f.depth_m.shape:
            raise InputError(
                f"frame {f.index}: colour {f.color.shape[1]}x{f.color.shape[0]} and depth "
                f"{f.depth_m.shape[1]}x{f.depth_m.shape[0]} differ; labels need colour registered to depth"
            )
        labels = label_frame(boxes, f.intrinsics, f.T_map_camera, f.depth_m, config)
        H, W = f.depth_m.shape
        lines, items = [], []
        for lb in labels:
            if lb.skipped:
                manifest["skipped"][lb.skipped] = manifest["skipped"].get(lb.skipped, 0) + 1
                continue
            poly = mask_polygon(lb.mask)
            if poly is None:
                continue
            norm = poly / [W, H]
            lines.append(f"{CLASSES.index(lb.class_name)} " + " ".join(f"{v:.5f}" for v in norm.ravel()))
            manifest["instances"][lb.class_name] += 1
            items.append(
                {
                    "landmark_id": lb.landmark_id,
                    "class": lb.class_name,
                    "pixels": lb.pixels,
                    "visibility": round(lb.visibility, 3),
                    "truncation": round(lb.truncation, 3),
                    "fill": round(lb.fill, 3),
                }
            )
            mine = tiles.setdefault(lb.landmark_id, [])
            quality = lb.visibility * (1 - lb.truncation)
            if len(mine) < TILES_PER_LANDMARK or quality > mine[-1][0]:
                mine.append((quality, f.index, _tile(f.color, lb)))
                mine.sort(key=lambda t: (-t[0], t[1]))
                del mine[TILES_PER_LANDMARK:]
        name = f"f{f.index:06d}"
        bgr = cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(out / "images" / split / f"{name}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92]):
            raise InputError(f"cannot write {out / 'images' / split / name}.jpg")
        (out / "labels" / split / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        manifest["images"][split] += 1
        manifest["frames"].append({"image": f"images/{split}/{name}.jpg", "stamp_ns": f.stamp_ns, "instances": items})
    if seen == 0:
        raise InputError("the recording has no usable frames (colour, depth and a pose at each stamp)")
    if sum(manifest["images"].values()) and not manifest["images"]["val"] and val_fraction > 0:
        manifest["warning"] = "too few frames for a val split: every image is in train"
    data = {"path": str(out.resolve()), "train": "images/train", "val": "images/val", "names": dict(enumerate(CLASSES))}
    (out / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    # Every landmark once before any twice: the operator looks each one over.
    rounds = [[mine[k][2] for _, mine in sorted(tiles.items()) if len(mine) > k] for k in range(TILES_PER_LANDMARK)]
    sheet = contact_sheet([t for r in rounds for t in r][:SHEET_TILES])
    if sheet is not None:
        cv2.imwrite(str(out / "contact_sheet.jpg"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return manifest


def _tile(color: NDArray[np.uint8], lb: InstanceLabel) -> NDArray[np.uint8]:
    """The label's crop (its box, with a margin), mask tinted and outlined, the class written on it."""
    ys, xs = np.nonzero(lb.mask)
    H, W = lb.mask.shape
    y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
    m = max(y1 - y0, x1 - x0) // 6 + 4
    y0, y1, x0, x1 = max(y0 - m, 0), min(y1 + m, H), max(x0 - m, 0), min(x1 + m, W)
    img = color.copy()
    tint = img[lb.mask].astype(np.float32) * 0.6 + np.array([0, 255, 0], np.float32) * 0.4
    img[lb.mask] = tint.astype(np.uint8)
    contours, _ = cv2.findContours(lb.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, (255, 255, 0), 1)
    scale = TILE_PX / max(y1 - y0, x1 - x0)
    size = (max(int((x1 - x0) * scale), 1), max(int((y1 - y0) * scale), 1))
    crop: NDArray[np.uint8] = np.asarray(cv2.resize(img[y0:y1, x0:x1], size), dtype=np.uint8)
    tile = np.full((TILE_PX, TILE_PX, 3), 32, np.uint8)
    tile[: crop.shape[0], : crop.shape[1]] = crop
    cv2.putText(tile, f"{lb.class_name} #{lb.landmark_id}", (3, TILE_PX - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    return tile


def contact_sheet(tiles: list[NDArray[np.uint8]], columns: int = 6) -> NDArray[np.uint8] | None:
    """Tiles in a grid (RGB), None without tiles."""
    if not tiles:
        return None
    rows = math.ceil(len(tiles) / columns)
    sheet = np.full((rows * TILE_PX, columns * TILE_PX, 3), 16, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        sheet[r * TILE_PX : (r + 1) * TILE_PX, c * TILE_PX : (c + 1) * TILE_PX] = t
    return sheet
