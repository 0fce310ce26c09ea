"""Replay a bag: offline through :func:`engine.pipeline.map_frame`, or online into a semmap server.

Both read the same :class:`~app.ros._bag.RosBag` frames (depth at its stamp, pose from TF at that
stamp). Offline, detections come from the bag's edge-detections topic or a local ONNX detector;
online, the robot's edge detections are forwarded, or the colour image for the server's detector.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.protocol import encode_color_blob, encode_depth_blob, frame_message, hello_message, tf_fields
from app.ros._bag import BagError, BagFrame, RosBag
from app.ros._export import landmark_record
from engine.depth import encode_depth
from engine.detections import Detections
from engine.occupancy import GridConfig, LogOddsGrid, OccupancyMap
from engine.pipeline import map_frame
from engine.registration import Landmark, Registrar, RegistrarConfig
from engine.registration.config import WEAK_CONF
from engine.transforms import F64

Detector = Callable[[NDArray[np.uint8]], Detections]


@dataclass
class ReplaySummary:
    """What a replay did: frames mapped and why others were not, landmarks, time."""

    depth_images: int
    frames_used: int
    dropped: dict[str, int]
    color_without_depth: int
    landmarks: int
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "depth_images": self.depth_images,
            "frames_used": self.frames_used,
            "dropped": dict(self.dropped),
            "color_without_depth": self.color_without_depth,
            "landmarks": self.landmarks,
            "seconds": round(self.seconds, 3),
            **self.extra,
        }

    def lines(self) -> list[str]:
        names = {
            "no_tf_at_stamp": "no TF at the image stamp",
            "tf_not_connected": "TF not connected",
            "no_detections": "no edge detections within the slop",
            "no_color": "no colour for the detector",
        }
        out = [f"frames used: {self.frames_used} of {self.depth_images} depth images"]
        for reason, n in sorted(self.dropped.items()):
            out.append(f"dropped ({names.get(reason, reason)}): {n}")
        if self.color_without_depth:
            out.append(f"colour images without depth within the slop: {self.color_without_depth}")
        for k, v in self.extra.items():
            out.append(f"{k.replace('_', ' ')}: {v}")
        out.append(f"landmarks: {self.landmarks}")
        rate = self.depth_images / self.seconds if self.seconds > 0 else 0.0
        out.append(f"time: {self.seconds:.1f} s ({rate:.1f} depth images/s)")
        return out


@dataclass
class OfflineResult:
    summary: ReplaySummary
    landmarks: list[Landmark]
    poses: list[tuple[int, F64]]
    grid: OccupancyMap | None
    registrar: Registrar


UP_AXES = ("z", "y", "-y")
"""The fixed frame's up axis (``--up``): ROS map frames are z-up (REP-103); Open3D, 7-Scenes and other vision
worlds are often y-up or (-y)-up."""
UP_CHECK_FRAMES = 15
"""Posed frames looked at before the up check (:func:`check_z_up`) decides."""


def up_transform(up: str) -> F64:
    """``T_map_fixed``: the rotation that turns the fixed frame's ``up`` axis into the map's z."""
    if up not in UP_AXES:
        raise BagError(f"--up {up!r} unknown; expected one of {', '.join(UP_AXES)}")
    c = {"z": 0.0, "y": math.pi / 2, "-y": -math.pi / 2}[up]
    T = np.eye(4)
    T[1:3, 1:3] = [[math.cos(c), -math.sin(c)], [math.sin(c), math.cos(c)]]  # about x: y -> z for +90 degrees
    return T


def check_z_up(poses: list[F64], fixed_frame: str) -> None:
    """Refuse a fixed frame that is not z-up. A robot's (or a hand-held) camera looks about level, so its image's
    down axis (optical +y) points down the world's up axis; in a z-up map its z component is near -1 (-0.99 for a
    camera pitched 8 degrees). Median above -0.5: the map would be a side view (points above the ceiling, no floor)."""
    if not poses:
        return
    down = np.array([T[:3, 1] for T in poses])
    z = float(np.median(down[:, 2]))
    if z > -0.5:
        axis = np.median(down, axis=0)
        hint = "y" if axis[1] < -0.5 else "-y" if axis[1] > 0.5 else None
        raise BagError(
            f"the fixed frame {fixed_frame!r} is not z-up: the camera's image-down axis points along "
            f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f}) in it, where a z-up map has (0, 0, -1); the map would "
            f"be a side view. Pass --fixed-frame with a z-up frame (REP-103 map or odom)"
            + (f", or --up {hint} (offline) if {fixed_frame!r} is {hint}-up" if hint else "")
        )


def _no_detections(bag: RosBag) -> BagError:
    return BagError(
        f"nothing to map: the bag has no edge-detections topic (/semmap/detections, std_msgs/String), no "
        f"--detector was given and the occupancy grid is off; pass --detector model (or MODEL.onnx), drop "
        f"--no-occupancy, or replay online into a server that runs a detector. Topics used: {bag.plan.describe()}"
    )


def replay_offline(
    bag: RosBag,
    detector: Detector | None = None,
    progress: Callable[[int], None] | None = None,
    occupancy: bool = True,
    config: RegistrarConfig | None = None,
    weak_conf: float = WEAK_CONF,
    up: str = "z",
) -> OfflineResult:
    """Map every posed frame of ``bag`` in-process; ``occupancy`` also builds a log-odds grid; ``config``: the
    registrar's settings (None: the defaults); ``weak_conf``: a local ONNX detector's detections from this score
    up to their class's threshold are weak evidence, as the server's (1: none); ``up``: the fixed frame's up axis
    (:data:`UP_AXES`): the map is that frame turned z-up. A fixed frame that is not z-up is refused
    (:func:`check_z_up`) before anything is mapped."""
    landmarks = bag.plan.detections is not None or detector is not None
    if not landmarks and not occupancy:
        raise _no_detections(bag)
    if detector is not None and bag.plan.detections is None and bag.plan.color is None:
        raise BagError(f"--detector needs colour images and the bag has none; topics used: {bag.plan.describe()}")
    t0 = time.perf_counter()
    reg = Registrar(config)
    grid = LogOddsGrid(GridConfig()) if occupancy else None
    poses: list[tuple[int, F64]] = []
    extra_drops: dict[str, int] = {}
    T_map_fixed = up_transform(up)
    for k, f in enumerate(_checked_up(bag, T_map_fixed)):
        if progress is not None:
            progress(k + 1)
        if f.T_map_camera is None:
            continue
        det, weak = f.detections, None
        if det is None and detector is not None:
            if f.color is None:
                extra_drops["no_color"] = extra_drops.get("no_color", 0) + 1
                continue
            split = getattr(detector, "split", None)  # a ServerDetector; a plain callable gives no weak ones
            det, weak = split(f.color, weak_conf) if split is not None else (detector(f.color), None)
        if det is not None:  # without detections the bag still gives poses and the occupancy grid
            map_frame(reg, det, f.depth_m, bag.intrinsics, f.T_map_camera, f.stamp_ns, weak=weak)
        poses.append((f.stamp_ns, f.T_map_camera))
        if grid is not None:
            grid.integrate(f.depth_m, bag.intrinsics, f.T_map_camera)
    _check_any_posed(bag)
    dropped = {**bag.stats.dropped, **extra_drops}
    used = bag.stats.frames - sum(extra_drops.values())
    lms = reg.landmarks()
    note = {} if landmarks else {"detections": "none in the bag and no --detector: the occupancy grid only"}
    summary = ReplaySummary(
        bag.stats.depth_images, used, dropped, bag.stats.color_without_depth, len(lms), time.perf_counter() - t0, note
    )
    occ = grid.to_occupancy_map() if grid is not None and grid.frames else None
    return OfflineResult(summary, lms, poses, occ, reg)


def _check_any_posed(bag: RosBag) -> None:
    st = bag.stats
    if st.depth_images and st.frames == 0 and (st.dropped.get("no_tf_at_stamp") or st.dropped.get("tf_not_connected")):
        raise BagError(
            f"none of the {st.depth_images} depth images got a pose: TF from {bag.fixed_frame!r} to "
            f"{bag.camera_frame!r} never covers their stamps (dropped: {st.dropped}); "
            f"frames found: {bag.frames_found()}"
        )


def _checked_up(bag: RosBag, T_map_fixed: F64) -> Iterator[BagFrame]:
    """The bag's frames posed in the map (``T_map_fixed`` applied), held back until :data:`UP_CHECK_FRAMES` posed
    ones show that the map is z-up (:func:`check_z_up`)."""
    held: list[BagFrame] = []
    checked = False
    for f in bag.frames():
        if f.T_map_camera is not None:
            f = replace(f, T_map_camera=T_map_fixed @ f.T_map_camera)
        if checked:
            yield f
            continue
        held.append(f)
        posed = [h.T_map_camera for h in held if h.T_map_camera is not None]
        if len(posed) >= UP_CHECK_FRAMES:
            check_z_up(posed, bag.fixed_frame)
            checked = True
            yield from held
            held = []
    if not checked:
        check_z_up([h.T_map_camera for h in held if h.T_map_camera is not None], bag.fixed_frame)
        yield from held


def write_offline(result: OfflineResult, out_dir: str | Path, map_name: str, bag: RosBag) -> list[Path]:
    """``landmarks.json`` (summary + REST-shaped landmark records), ``map.yaml``/``map.pgm`` (the
    occupancy grid from the replayed depth, when there is one) and ``registrar_state.json``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "format": "semmap-landmarks",
        "version": 1,
        "map": map_name,
        "frame_id": bag.fixed_frame,
        "bag": str(bag.path),
        "topics": vars(bag.plan),
        "summary": result.summary.as_dict(),
        "landmarks": [landmark_record(lm) for lm in result.landmarks],
    }
    paths = [out / "landmarks.json"]
    paths[0].write_text(json.dumps(doc, indent=1) + "\n")
    (out / "registrar_state.json").write_text(json.dumps(result.registrar.export_state()) + "\n")
    paths.append(out / "registrar_state.json")
    if result.grid is not None:
        paths.append(result.grid.save(out / "map"))
    return paths


# --------------------------------------------------------------------------- online
COLOR_FORMATS = ("png", "jpeg")
"""How raw colour images travel online: PNG (lossless, the default: the server's detector sees the pixels an
offline replay sees) or JPEG (quality 85, a third of the bytes, other pixels)."""


def frame_messages(
    bag: RosBag, color_format: str = "png", grid: LogOddsGrid | None = None
) -> Iterator[dict[str, Any]]:
    """The bag's posed frames as protocol ``frame`` messages (TF edges since the previous one sent;
    edge detections when the bag has them, else the colour for the server's detector, raw colour encoded as
    ``color_format``). ``grid``: each posed frame's depth is also integrated into it, as the offline replay does."""
    if color_format not in COLOR_FORMATS:
        raise BagError(f"colour format {color_format!r} unknown; expected one of {', '.join(COLOR_FORMATS)}")
    carry: list[dict[str, Any]] = []
    for f in _checked_up(bag, np.eye(4)):  # the server maps in the fixed frame as it is: it must be z-up
        carry += [tf_fields(s.parent, s.child, s.stamp_ns, s.T) for s in f.tf]
        if f.T_map_camera is None:
            continue
        if grid is not None:
            grid.integrate(f.depth_m, bag.intrinsics, f.T_map_camera)
        yield protocol_frame(f, bag.depth_encoding, carry, color_format)
        carry = []


def protocol_frame(
    f: BagFrame, depth_encoding: str, tf: list[dict[str, Any]], color_format: str = "png"
) -> dict[str, Any]:
    """One posed frame as a ``frame`` message: depth as PNG-16 (16UC1) or raw+zstd (32FC1), the
    original JPEG/PNG bytes of a compressed colour image (a raw one encoded as ``color_format``), ``tf`` edges
    as given."""
    depth_fmt = "png16" if depth_encoding == "16UC1" else "raw+zstd"
    return frame_message(
        f.index,
        f.stamp_ns,
        encode_depth_blob(encode_depth(f.depth_m, depth_encoding), depth_fmt),
        _color_blob(f, color_format) if f.detection_items is None else None,
        tf,
        None,
        f.detection_items,
    )


def _color_blob(f: BagFrame, color_format: str) -> dict[str, Any] | None:
    if f.color_blob is not None:  # a compressed image's own bytes: the pixels the recording holds
        return {"format": f.color_blob[0], "data": f.color_blob[1]}
    return encode_color_blob(f.color, color_format) if f.color is not None else None


def bag_hello(bag: RosBag, map_name: str) -> dict[str, Any]:
    cam = bag.static_camera()
    return hello_message(
        map_name,
        bag.intrinsics,
        cam.T_base_camera,
        camera_frame=cam.camera,
        base_frame=cam.base,
        fixed_frame=bag.fixed_frame,
        depth_encoding=bag.depth_encoding,
        client=f"semmap replay ({bag.path.name})",
    )


def ensure_server_map(url: str, name: str, api_key: str | None = None) -> dict[str, Any]:
    """The map on the server, created empty (no grid) when it is not there."""
    from app.client import get_map, rest

    found = get_map(url, name, api_key)
    if found is not None:
        return found
    created: dict[str, Any] = rest(
        url, "POST", "/api/v1/maps", api_key, body={"name": name, "description": "created by semmap replay"}
    )
    return created


def _upload_grid(url: str, map_name: str, grid: LogOddsGrid, api_key: str | None) -> str:
    """Store ``grid`` as the map's occupancy grid (``POST /api/v1/maps/import``) unless the map has one already (an
    imported SLAM map is kept); returns what happened, for the summary."""
    import tempfile

    from app.client import ClientError, rest

    try:
        if rest(url, "GET", f"/api/v1/maps/{map_name}", api_key).get("has_grid"):
            return "kept the map's own grid"
    except ClientError as exc:
        if exc.status not in (401, 403):
            return f"not stored: could not check the map's own grid ({exc})"
        # a robot key may not read maps: try the upload, which says why it is refused
    occ = grid.to_occupancy_map()
    with tempfile.TemporaryDirectory() as tmp:
        y = occ.save(Path(tmp) / "map")
        files = {"yaml": ("map.yaml", y.read_bytes()), "image": ("map.pgm", (Path(tmp) / "map.pgm").read_bytes())}
    try:
        rest(url, "POST", "/api/v1/maps/import", api_key, files=files, fields={"name": map_name})
    except ClientError as exc:
        return f"not stored ({exc}); store it with an admin key: semmap replay --offline, then semmap map import"
    return f"stored, {occ.width}x{occ.height} cells at {occ.resolution} m"


def replay_online(
    bag: RosBag,
    url: str,
    map_name: str,
    robot_id: str = "bag-replay",
    api_key: str | None = None,
    rate: float | None = 1.0,
    window: int = 8,
    progress: Callable[[int], None] | None = None,
    color_format: str = "png",
    occupancy: bool = True,
) -> tuple[ReplaySummary, list[dict[str, Any]]]:
    """Stream the bag to the service at ``rate`` x its recorded frame rate (None: as fast as a window
    of ``window`` unacknowledged frames allows); returns the summary and the server's landmarks. Raw colour
    travels as ``color_format`` (:data:`COLOR_FORMATS`). ``occupancy``: the log-odds grid of the streamed depth (the
    offline replay's) is built on the way and stored as the map's grid when the stream ends, if the map has none
    yet (an admin key's right; with another key the summary says it was not stored)."""
    from app.client import RobotClient, rest, stream_frames

    if bag.plan.detections is None and bag.plan.color is None:
        raise BagError(
            "the bag has neither edge detections nor colour images: the server has nothing to detect on; "
            f"topics used: {bag.plan.describe()}"
        )
    hello = bag_hello(bag, map_name)
    ensure_server_map(url, map_name, api_key)
    rate_hz = None
    if rate is not None and bag.duration_s > 0:
        rate_hz = max(bag.n_depth - 1, 1) / bag.duration_s * rate
    t0 = time.perf_counter()

    async def go() -> Any:
        async with RobotClient(url, robot_id, hello, api_key) as client:
            messages = frame_messages(bag, color_format, grid)
            return await stream_frames(client, messages, rate_hz=rate_hz, window=window, progress=progress)

    grid = LogOddsGrid(GridConfig()) if occupancy else None
    stats = asyncio.run(go())
    _check_any_posed(bag)
    stored = _upload_grid(url, map_name, grid, api_key) if grid is not None and grid.frames else None
    landmarks: list[dict[str, Any]] = rest(url, "GET", f"/api/v1/maps/{map_name}/landmarks", api_key)
    extra = {
        "sent": stats.sent,
        "accepted": stats.accepted,
        "dropped_by_server": stats.dropped,
        "rejected_by_server": stats.rejected,
        **({"occupancy_grid": stored} if stored else {}),
    }
    summary = ReplaySummary(
        bag.stats.depth_images,
        bag.stats.frames,
        dict(bag.stats.dropped),
        bag.stats.color_without_depth,
        len(landmarks),
        time.perf_counter() - t0,
        extra,
    )
    return summary, landmarks
