"""ROS map_server files (YAML + PGM/PNG), read and written exactly as Nav2's ``map_io`` does.

YAML fields: ``image`` (relative to the YAML's folder), ``resolution`` (m/cell), ``origin``
``[x, y, yaw]`` (the pose of the lower-left pixel's corner in ``map``), ``negate``, ``occupied_thresh``,
``free_thresh``, ``mode`` (trinary | scale | raw). Image row 0 is the top of the map (largest y);
``OccupancyMap.data`` is in ``nav_msgs/OccupancyGrid`` order instead: row 0 is the bottom (origin).
Cell values: -1 unknown, 0 free ... 100 occupied.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from engine.errors import MapFormatError

UNKNOWN = -1
FREE = 0
OCCUPIED = 100


class MapMode(enum.StrEnum):
    TRINARY = "trinary"
    SCALE = "scale"
    RAW = "raw"

    @classmethod
    def parse(cls, value: str) -> MapMode:
        try:
            return cls(str(value).lower())
        except ValueError:
            raise MapFormatError(f"map mode {value!r} unknown; expected one of: trinary, scale, raw") from None


@dataclass(eq=False)
class OccupancyMap:
    """A 2D occupancy grid: ``data`` int8 (height, width), row 0 at the origin (bottom) row.

    ``origin`` is ``(x, y, yaw)`` of the lower-left cell's outer corner in the map frame.
    """

    data: NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    frame_id: str = "map"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.dtype != np.int8:
            raise MapFormatError(
                f"occupancy data must be int8 (height, width), got {self.data.dtype} {self.data.shape}"
            )
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise MapFormatError(f"resolution must be a positive number of metres per cell, got {self.resolution}")
        if not (0.0 <= self.free_thresh < self.occupied_thresh <= 1.0):
            raise MapFormatError(
                f"need 0 <= free_thresh < occupied_thresh <= 1, got {self.free_thresh}, {self.occupied_thresh}"
            )

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    # ------------------------------------------------------------------ geometry
    def world_to_cell(self, xy: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Cell indices ``(col, row)`` of map-frame points (N, 2) (may lie outside the grid)."""
        p = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        ox, oy, yaw = self.origin
        dx, dy = p[:, 0] - ox, p[:, 1] - oy
        c, s = math.cos(yaw), math.sin(yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (
            np.floor(lx / self.resolution).astype(np.intp),
            np.floor(ly / self.resolution).astype(np.intp),
        )

    def cell_to_world(self, col: ArrayLike, row: ArrayLike) -> NDArray[np.float64]:
        """Map-frame centres (N, 2) of cells ``(col, row)``."""
        cc = np.asarray(col, dtype=np.float64).reshape(-1)
        rr = np.asarray(row, dtype=np.float64).reshape(-1)
        lx, ly = (cc + 0.5) * self.resolution, (rr + 0.5) * self.resolution
        ox, oy, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        return np.stack([ox + c * lx - s * ly, oy + s * lx + c * ly], axis=1)

    def free_mask(self) -> NDArray[np.bool_]:
        """Cells that are free by this map's thresholds (value <= free_thresh * 100)."""
        d = self.data
        return np.asarray((d >= 0) & (d <= round(self.free_thresh * 100)))

    def occupied_mask(self) -> NDArray[np.bool_]:
        d = self.data
        return np.asarray((d >= round(self.occupied_thresh * 100)) & (d <= 100))

    def unknown_mask(self) -> NDArray[np.bool_]:
        return np.asarray(~(self.free_mask() | self.occupied_mask()))

    def counts(self) -> dict[str, int]:
        return {
            "free": int(self.free_mask().sum()),
            "occupied": int(self.occupied_mask().sum()),
            "unknown": int(self.unknown_mask().sum()),
        }

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, yaml_path: str | Path) -> OccupancyMap:
        """Read a map_server YAML and its image as Nav2's ``loadMapFromYaml`` does."""
        path = Path(yaml_path)
        try:
            meta = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise MapFormatError(f"cannot read map YAML {path}: {exc}") from exc
        if not isinstance(meta, dict):
            raise MapFormatError(f"{path}: expected a YAML mapping, got {type(meta).__name__}")
        missing = [k for k in ("image", "resolution", "origin", "occupied_thresh", "free_thresh") if k not in meta]
        if missing:
            raise MapFormatError(f"{path}: missing required fields {missing}")
        try:
            resolution = float(meta["resolution"])
            origin = [float(v) for v in meta["origin"]]
            occ_t, free_t = float(meta["occupied_thresh"]), float(meta["free_thresh"])
            negate = bool(int(meta.get("negate", 0)))
        except (TypeError, ValueError) as exc:
            raise MapFormatError(f"{path}: malformed numeric field: {exc}") from exc
        if len(origin) != 3:
            raise MapFormatError(f"{path}: origin must be [x, y, yaw], got {meta['origin']}")
        mode = MapMode.parse(meta.get("mode", "trinary"))
        image_path = Path(str(meta["image"]))
        if not image_path.is_absolute():
            image_path = path.parent / image_path
        img = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise MapFormatError(f"{path}: cannot read map image {image_path}")
        data = image_to_cells(img, mode, negate, occ_t, free_t)
        extra = {k: v for k, v in meta.items() if k not in _YAML_FIELDS}
        return cls(
            data,
            resolution,
            (origin[0], origin[1], origin[2]),
            occ_t,
            free_t,
            str(meta.get("frame_id", "map")),
            extra,
        )

    def save(self, stem: str | Path, mode: str = "trinary", image_format: str | None = None) -> Path:
        """Write ``<stem>.yaml`` and ``<stem>.pgm`` (``.png`` for scale) as Nav2's map saver does.

        Returns the YAML path.
        """
        m = MapMode.parse(mode)
        fmt = (image_format or ("png" if m is MapMode.SCALE else "pgm")).lower()
        if m is MapMode.SCALE and fmt not in ("png",):
            raise MapFormatError("scale mode needs transparency: use image_format='png'")
        stem = Path(stem)
        stem.parent.mkdir(parents=True, exist_ok=True)
        image_path = stem.with_name(stem.name + "." + fmt)
        img = cells_to_image(self.data, m, self.occupied_thresh, self.free_thresh)
        if not cv2.imwrite(str(image_path), img):
            raise MapFormatError(f"cannot write map image {image_path}")
        yaml_path = stem.with_name(stem.name + ".yaml")
        ox, oy, yaw = self.origin
        free_thresh = self.free_thresh
        if m is MapMode.TRINARY and free_thresh > _UNKNOWN_OCC:
            # Nav2 reads pixel 205 (unknown) as occ = 0.196: with a larger free_thresh it would load
            # as free. The pixels are already classified, so a lower threshold changes nothing else.
            free_thresh = _TRINARY_FREE_THRESH
        yaml_path.write_text(
            f"image: {image_path.name}\n"
            f"mode: {m.value}\n"
            f"resolution: {self.resolution!r}\n"
            f"origin: [{ox!r}, {oy!r}, {yaw!r}]\n"
            "negate: 0\n"
            f"occupied_thresh: {self.occupied_thresh!r}\n"
            f"free_thresh: {free_thresh!r}\n"
        )
        return yaml_path


_UNKNOWN_OCC = 1.0 - 205 / 255  # 0.19608: what Nav2 computes for a trinary "unknown" pixel
_TRINARY_FREE_THRESH = 0.196

_YAML_FIELDS = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}


def image_to_cells(
    img: NDArray[Any], mode: MapMode, negate: bool, occupied_thresh: float, free_thresh: float
) -> NDArray[np.int8]:
    """Nav2's pixel -> cell rule; returns OccupancyGrid-ordered int8 (row 0 = bottom)."""
    if img.dtype == np.uint16:
        scale = 65535.0
    elif img.dtype == np.uint8:
        scale = 255.0
    else:
        raise MapFormatError(f"map image must be 8- or 16-bit, got {img.dtype}")
    alpha = None
    if img.ndim == 2:
        color = img.astype(np.float64)
        channels = [color]
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        channels = [img[:, :, i].astype(np.float64) for i in range(3)]
        if img.shape[2] == 4:
            alpha = img[:, :, 3]
            if mode is MapMode.TRINARY:
                channels.append(alpha.astype(np.float64))
    else:
        raise MapFormatError(f"map image must be grey, RGB or RGBA, got shape {img.shape}")
    shade: NDArray[np.float64] = np.mean(np.stack(channels), axis=0) / scale
    occ = shade if negate else 1.0 - shade
    out = np.full(shade.shape, UNKNOWN, np.int8)
    if mode is MapMode.TRINARY:
        out[occupied_thresh < occ] = OCCUPIED
        out[occ < free_thresh] = FREE
    elif mode is MapMode.SCALE:
        mid = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        out[:] = np.clip(mid, -128, 127).astype(np.int8)
        out[occupied_thresh < occ] = OCCUPIED
        out[occ < free_thresh] = FREE
        if alpha is not None:
            out[alpha != (65535 if scale > 255 else 255)] = UNKNOWN
    else:
        pct = np.rint(shade * 255)
        ok = (pct >= 0) & (pct <= 100)
        out[ok] = pct[ok].astype(np.int8)
    return np.ascontiguousarray(out[::-1])


def cells_to_image(
    data: NDArray[np.int8], mode: MapMode, occupied_thresh: float, free_thresh: float
) -> NDArray[np.uint8]:
    """Nav2's cell -> pixel rule (8-bit); input OccupancyGrid-ordered, output image-ordered."""
    d = data[::-1].astype(np.int16)
    unknown = (d < 0) | (d > 100)
    if mode is MapMode.TRINARY:
        free_i, occ_i = round(free_thresh * 100.0), round(occupied_thresh * 100.0)
        img = np.full(d.shape, 205, np.uint8)
        img[~unknown & (d <= free_i)] = 254
        img[~unknown & (d >= occ_i) & ~(d <= free_i)] = 0
        return img
    if mode is MapMode.SCALE:
        grey = np.rint((100.0 - np.clip(d, 0, 100)) / 100.0 * 255.0).astype(np.uint8)
        grey[unknown] = 128
        alpha = np.where(unknown, 0, 255).astype(np.uint8)
        return np.dstack([grey, grey, grey, alpha])
    img = np.where(unknown, 255, np.clip(d, 0, 100)).astype(np.uint8)
    return img
