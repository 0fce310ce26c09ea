"""Recordings: the frames a robot maps, kept as ROS 2 bags (MCAP) for labelling the building's own training data
(``semmap model autolabel``) or replaying (``semmap replay``).

Opt-in with ``SEMMAP_RECORD`` (``all``, or map names and robot ids, comma-separated). A robot's session is written
to ``SEMMAP_RECORD_DIR/<map>/<robot>-session<id>/chunk-NNNNN/``, one rosbag2 (MCAP) per ``CHUNK_FRAMES`` mapped
frames; a chunk is complete once closed, so a crash loses at most the open one. Each frame is written as
``/camera/depth/image_raw`` (``sensor_msgs/Image`` 16UC1, millimetres), ``/camera/color/image_raw/compressed``
(JPEG), ``/camera/color/camera_info`` and ``/tf`` (``map -> base_link`` at the image stamp, the pose the frame was
mapped with); ``/tf_static`` holds ``base_link -> camera`` once per chunk. When the directory grows past
``SEMMAP_RECORD_MAX_MB``, the oldest closed chunks are deleted first. Writing happens on its own thread with a
bounded queue: a slow disk drops recorded frames (counted), never mapped ones.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import re
import shutil
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.depth import encode_depth
from engine.stamps import to_ros_time
from engine.transforms import F64, invert_transform

log = logging.getLogger("semmap.recorder")

CHUNK_FRAMES = 300
QUEUE_FRAMES = 32
DEPTH_TOPIC = "/camera/depth/image_raw"
COLOR_TOPIC = "/camera/color/image_raw/compressed"
INFO_TOPIC = "/camera/color/camera_info"


def _names(spec: str) -> set[str]:
    """``SEMMAP_RECORD``'s names; empty when it is off."""
    names = {s.strip() for s in spec.split(",") if s.strip()}
    return set() if names & {"off", "0", "false", "no"} else names


def recording_on(spec: str) -> bool:
    """Whether ``SEMMAP_RECORD`` asks for any recording at all."""
    return bool(_names(spec))


def wanted(spec: str, map_name: str, robot_id: str) -> bool:
    """Whether ``SEMMAP_RECORD`` (``off``, ``all``, or names) asks for this map's or robot's frames."""
    names = _names(spec)
    return "all" in names or map_name in names or robot_id in names


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "_"


def disk_usage(root: Path) -> int:
    total = 0
    for f in root.rglob("*"):
        with contextlib.suppress(OSError):  # gone meanwhile
            if f.is_file():
                total += f.stat().st_size
    return total


def _closed_at(chunk: Path) -> float:
    try:
        return (chunk / "metadata.yaml").stat().st_mtime
    except OSError:
        return float("inf")


_LIMIT_LOCK = threading.Lock()
"""One clean-up at a time: every robot's writer thread shares the directory."""


def enforce_limit(root: Path, max_bytes: int, keep: Sequence[Path] = ()) -> list[Path]:
    """Delete the oldest closed chunks under ``root`` (those with a ``metadata.yaml``: rosbags writes it on close,
    so an open chunk is never taken; nor one in ``keep``) until the directory holds at most ``max_bytes``; returns
    what was deleted."""
    with _LIMIT_LOCK:
        total = disk_usage(root)
        gone: list[Path] = []
        if total <= max_bytes:
            return gone
        for chunk in sorted((m.parent for m in root.rglob("metadata.yaml")), key=_closed_at):
            if total <= max_bytes:
                break
            if chunk in keep:
                continue
            size = disk_usage(chunk)
            shutil.rmtree(chunk, ignore_errors=True)
            total -= size
            gone.append(chunk)
            parent = chunk.parent
            with contextlib.suppress(OSError):  # a new chunk may appear in it meanwhile
                if parent != root and not any(parent.iterdir()):
                    parent.rmdir()
        return gone


@dataclass(frozen=True, eq=False)
class _Item:
    stamp_ns: int
    depth_m: NDArray[np.float32]
    color: NDArray[np.uint8] | None
    T_map_camera: F64


class Recorder:
    """One robot's session on one map, written in the background (see the module's docstring)."""

    def __init__(
        self,
        root: Path,
        map_name: str,
        robot_id: str,
        session_id: int,
        camera_info: dict[str, Any],
        T_base_camera: F64,
        frame_ids: tuple[str, str, str],
        max_bytes: int,
        chunk_frames: int = CHUNK_FRAMES,
        on_error: Callable[[Exception], None] | None = None,
    ) -> None:
        self.root = root
        self.dir = root / _safe(map_name) / f"{_safe(robot_id)}-session{session_id}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.camera_info = camera_info
        self.T_base_camera = T_base_camera
        self.T_camera_base = invert_transform(T_base_camera)
        self.fixed, self.base, self.camera = frame_ids
        self.max_bytes = max_bytes
        self.chunk_frames = chunk_frames
        self.on_error = on_error
        self.written = 0
        self.dropped = 0
        self._queue: queue.Queue[_Item | None] = queue.Queue(QUEUE_FRAMES)
        self._writer: Any = None
        self._chunk: Path | None = None
        self._in_chunk = 0
        self._conns: dict[str, Any] = {}
        self._failed = False
        numbers = [int(p.name[6:]) for p in self.dir.glob("chunk-*") if re.fullmatch(r"[0-9]+", p.name[6:])]
        self._next_chunk = max(numbers, default=0) + 1
        """Chunks are numbered on from the highest there (older ones may have been deleted for space)."""
        self._thread = threading.Thread(target=self._run, name=f"record-{robot_id}", daemon=True)
        self._thread.start()

    def add(self, stamp_ns: int, depth_m: NDArray[np.float32], color: NDArray[np.uint8] | None, T: F64) -> None:
        """Queue one mapped frame (BGR colour, or None); dropped when the writer is behind or has failed."""
        if self._failed:
            self.dropped += 1
            return
        try:
            self._queue.put_nowait(_Item(stamp_ns, depth_m, color, T))
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued and close the open chunk (within ``timeout``; a writer that has failed is gone)."""
        if self._thread.is_alive():
            with contextlib.suppress(queue.Full):
                self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)
        if self.written or self.dropped:
            log.info("recorded %d frames to %s (%d dropped)", self.written, self.dir, self.dropped)

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    break
                if not self._failed:
                    self._write(item)
        except Exception as exc:  # a full disk, a deleted directory: mapping goes on without the recording
            self._failed = True
            log.exception("recording to %s stopped", self.dir)
            if self.on_error is not None:
                self.on_error(exc)
        finally:
            try:
                self._close_chunk()
            except Exception:
                log.exception("recording to %s: the last chunk could not be closed", self.dir)

    def _open_chunk(self) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        from app.ros import typestore

        self._chunk = self.dir / f"chunk-{self._next_chunk:05d}"
        self._next_chunk += 1
        self._store = typestore()
        self._writer = Writer(self._chunk, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns = {}
        self._in_chunk = 0

    def _put(self, topic: str, msgtype: str, fields: dict[str, Any], stamp_ns: int) -> None:
        from app.ros import to_ros

        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self._store)
        data = self._store.serialize_cdr(to_ros(msgtype, fields, self._store), msgtype)
        self._writer.write(self._conns[topic], int(stamp_ns), data)

    def _write(self, item: _Item) -> None:
        from app.ros import transform_stamped

        if self._writer is None:
            self._open_chunk()
            static = transform_stamped(self.base, self.camera, item.stamp_ns, self.T_base_camera)
            self._put("/tf_static", "tf2_msgs/msg/TFMessage", {"transforms": [static]}, max(item.stamp_ns - 1, 0))
        stamp = to_ros_time(item.stamp_ns)
        header = {"stamp": stamp, "frame_id": self.camera}
        T_map_base = item.T_map_camera @ self.T_camera_base
        pose = {"transforms": [transform_stamped(self.fixed, self.base, item.stamp_ns, T_map_base)]}
        self._put("/tf", "tf2_msgs/msg/TFMessage", pose, item.stamp_ns)
        self._put(INFO_TOPIC, "sensor_msgs/msg/CameraInfo", {**self.camera_info, "header": header}, item.stamp_ns)
        mm = np.ascontiguousarray(encode_depth(item.depth_m, "16UC1"))
        h, w = mm.shape
        depth = {"header": header, "height": h, "width": w, "encoding": "16UC1", "is_bigendian": 0,
                 "step": 2 * w, "data": mm.tobytes()}  # fmt: skip
        self._put(DEPTH_TOPIC, "sensor_msgs/msg/Image", depth, item.stamp_ns)
        if item.color is not None:
            ok, jpg = cv2.imencode(".jpg", item.color, [cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                fields = {"header": header, "format": "bgr8; jpeg compressed bgr8", "data": jpg.tobytes()}
                self._put(COLOR_TOPIC, "sensor_msgs/msg/CompressedImage", fields, item.stamp_ns)
        self.written += 1
        self._in_chunk += 1
        if self._in_chunk >= self.chunk_frames:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.close()
        finally:
            self._writer = None
        enforce_limit(self.root, self.max_bytes)
