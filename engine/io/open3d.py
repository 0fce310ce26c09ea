"""Open3D-style RGB-D folders: ``color/*.jpg``, ``depth/*.png`` (16-bit mm), a ``.log`` trajectory."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.depth import DepthEncoding, DepthRange, decode_depth
from engine.errors import InputError, MapFormatError
from engine.transforms import F64, as_transform


def load_open3d_trajectory(path: str | Path) -> list[F64]:
    """Camera-to-world poses ``T_world_camera`` (4, 4) from an Open3D ``.log`` file.

    The format repeats a line ``i j k`` and four rows of a 4x4 matrix.
    """
    p = Path(path)
    try:
        lines = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
    except OSError as exc:
        raise MapFormatError(f"cannot read trajectory {p}: {exc}") from exc
    if len(lines) % 5:
        raise MapFormatError(f"{p}: expected blocks of 5 lines (header + 4 rows), got {len(lines)} lines")
    poses = []
    for b in range(0, len(lines), 5):
        try:
            M = np.array([[float(v) for v in row] for row in lines[b + 1 : b + 5]])
        except ValueError as exc:
            raise MapFormatError(f"{p}: block {b // 5}: {exc}") from exc
        poses.append(as_transform(M, f"{p.name} block {b // 5}"))
    return poses


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One frame of a folder: colour BGR uint8 (H, W, 3), depth float32 metres, ``T_world_camera``."""

    index: int
    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    T_world_camera: F64


def load_rgbd_folder(
    folder: str | Path, valid: DepthRange = DepthRange(0.3, 6.0)
) -> tuple[CameraIntrinsics, Iterator[RGBDFrame]]:
    """Intrinsics and a lazy frame iterator of an Open3D-style folder.

    Expects ``camera_*.json`` (Open3D intrinsics), ``trajectory.log``, and ``rgbd.match``
    (``depth/x.png color/x.jpg`` per line) or same-named files in ``depth/`` and ``color/``.
    """
    root = Path(folder)
    cams = sorted(root.glob("camera*.json"))
    if not cams:
        raise InputError(f"{root}: no camera*.json intrinsics found")
    K = CameraIntrinsics.from_open3d_json(cams[0])
    poses = load_open3d_trajectory(root / "trajectory.log")
    match = root / "rgbd.match"
    if match.exists():
        pairs = [ln.split()[:2] for ln in match.read_text().splitlines() if ln.strip()]
    else:
        pairs = [[f"depth/{p.name}", f"color/{p.stem}.jpg"] for p in sorted((root / "depth").glob("*.png"))]
    if len(pairs) != len(poses):
        raise InputError(f"{root}: {len(pairs)} image pairs but {len(poses)} trajectory poses")

    def frames() -> Iterator[RGBDFrame]:
        for i, ((depth_name, color_name), T) in enumerate(zip(pairs, poses, strict=True)):
            raw = cv2.imread(str(root / depth_name), cv2.IMREAD_UNCHANGED)
            color = cv2.imread(str(root / color_name), cv2.IMREAD_COLOR)
            if raw is None or color is None:
                raise InputError(f"{root}: cannot read {depth_name} or {color_name}")
            yield RGBDFrame(i, np.asarray(color, dtype=np.uint8), decode_depth(raw, DepthEncoding.MM_16UC1, valid), T)

    return K, frames()
