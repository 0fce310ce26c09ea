"""A ROS 2 bag (sqlite3 ``.db3`` or MCAP, read with rosbags) as a stream of RGB-D frames with poses.

One pass over the chosen topics in bag order. Depth images are the frames; colour and edge
detections are paired to each by header stamp within ``slop``; TF samples feed a
:class:`engine.tf.TransformBuffer` and the pose is looked up **at the depth image's stamp**
(interpolated), once TF has run ``wait`` past that stamp. The stream's clock is the newest header
stamp seen, not the bag's receive time, so a bag recorded with a skewed clock still pairs correctly.
A short first pass reads the camera info and the TF tree, so a bag that can never give a pose fails
before the long pass with the frames it does have.
"""

from __future__ import annotations

import bisect
import contextlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.ros._convert import (
    RosConversionError,
    TFSample,
    color_from_message,
    depth_from_message,
    detections_from_json,
    intrinsics_from_camera_info,
    stamp_ns,
    tf_samples,
)
from app.ros._topics import TopicPlan, plan_topics
from app.ros._types import typestore
from engine.camera import CameraIntrinsics
from engine.detections import Detections
from engine.errors import ExtrapolationError, FramesNotConnectedError, InputError
from engine.tf import TransformBuffer
from engine.transforms import F64, compose

MS = 1_000_000


class BagError(InputError):
    """The bag cannot be replayed (unreadable, no pose for the camera, ...); says what it found."""


@dataclass(eq=False)
class BagFrame:
    """One depth image with what belongs to it. ``T_map_camera`` is None when TF gave no pose
    (``drop_reason`` says why); ``tf`` holds the dynamic TF samples read since the previous frame."""

    index: int
    stamp_ns: int
    depth_m: NDArray[np.float32]
    color: NDArray[np.uint8] | None
    color_blob: tuple[str, bytes] | None
    detections: Detections | None
    detection_items: list[dict[str, Any]] | None
    T_map_camera: F64 | None
    tf: list[TFSample]
    drop_reason: str = ""


@dataclass
class BagStats:
    depth_images: int = 0
    color_images: int = 0
    frames: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    color_without_depth: int = 0

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1


@dataclass(frozen=True)
class StaticCamera:
    """The static part of TF above the camera: ``T_base_camera`` with ``base`` the first frame whose
    link to its parent moves (what the protocol's ``hello`` carries)."""

    base: str
    camera: str
    T_base_camera: F64


class RosBag:
    """``RosBag(path)``: open, plan topics, read camera info and TF tree; :meth:`frames` streams."""

    def __init__(
        self,
        path: str | Path,
        *,
        depth_topic: str | None = None,
        color_topic: str | None = None,
        camera_info_topic: str | None = None,
        detections_topic: str | None = None,
        no_color: bool = False,
        fixed_frame: str = "map",
        camera_frame: str | None = None,
        slop_s: float = 0.02,
        wait_s: float = 0.5,
    ) -> None:
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag (a rosbag2 directory, a .db3 or an .mcap file)")
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore())
            self._reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError/AnyReaderError types
            raise BagError(f"{self.path}: cannot read as a ROS 2 bag: {exc}") from exc
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in self._reader.connections}
        self.counts: dict[str, int] = {}
        for c in self._reader.connections:
            self.counts[c.topic] = self.counts.get(c.topic, 0) + int(c.msgcount)
        self.plan: TopicPlan = plan_topics(
            self.topics, depth_topic, color_topic, camera_info_topic, detections_topic, no_color
        )
        self.fixed_frame = fixed_frame
        self.slop_ns = int(slop_s * 1e9)
        self.wait_ns = int(wait_s * 1e9)
        self.stats = BagStats()
        self._conns = {
            name: [c for c in self._reader.connections if c.topic == topic]
            for name, topic in vars(self.plan).items()
            if topic
        }
        self.intrinsics, info_frame = self._camera_info()
        self.static: list[TFSample] = []
        self.dynamic_edges: dict[str, str] = {}
        depth_frame, self.depth_encoding = self._first_depth()
        self.camera_frame = (camera_frame or info_frame or depth_frame).lstrip("/")
        self._read_tf_tree()
        self._check_tf()

    # ------------------------------------------------------------------ first pass
    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> RosBag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def n_depth(self) -> int:
        return self.counts.get(self.plan.depth, 0)

    @property
    def duration_s(self) -> float:
        return float(self._reader.duration) / 1e9

    def _messages(self, *names: str) -> Iterator[tuple[str, int, Any]]:
        conns = [c for n in names for c in self._conns.get(n, [])]
        if not conns:
            return  # (rosbags reads every topic for an empty list)
        by_id = {c.id: n for n in names for c in self._conns.get(n, [])}
        for conn, t, raw in self._reader.messages(connections=conns):
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # a corrupt or foreign-typed message
                raise BagError(f"{conn.topic}: message at bag time {t} cannot be decoded: {exc}") from exc
            yield by_id[conn.id], t, msg

    def _camera_info(self) -> tuple[CameraIntrinsics, str]:
        for _, _, msg in self._messages("camera_info"):
            try:
                return intrinsics_from_camera_info(msg), str(msg.header.frame_id).lstrip("/")
            except Exception as exc:
                raise BagError(f"{self.plan.camera_info}: unusable CameraInfo: {exc}") from exc
        raise BagError(f"{self.plan.camera_info} has no messages: the camera's intrinsics are unknown")

    def _first_depth(self) -> tuple[str, str]:
        """The first depth image's frame and its encoding as the service names it (16UC1 or 32FC1)."""
        for _, _, msg in self._messages("depth"):
            enc = str(getattr(msg, "format", None) or msg.encoding)
            return str(msg.header.frame_id).lstrip("/"), "32FC1" if enc.startswith("32FC1") else "16UC1"
        raise BagError(f"{self.plan.depth} has no messages: the bag has no depth images to replay")

    def _read_tf_tree(self) -> None:
        """All of /tf_static, then /tf until the camera connects to the fixed frame (all of it if never)."""
        for _, _, msg in self._messages("tf_static"):
            self.static += tf_samples(msg, static=True)
        for _, _, msg in self._messages("tf"):
            new = False
            for s in tf_samples(msg, static=False):
                new = new or s.child not in self.dynamic_edges
                self.dynamic_edges[s.child] = s.parent
            if new and self._connected():
                return

    def _connected(self) -> bool:
        return bool(set(self._chain(self.camera_frame)) & set(self._chain(self.fixed_frame)))

    def _parents(self) -> dict[str, str]:
        parents = {s.child: s.parent for s in self.static}
        parents.update(self.dynamic_edges)
        return parents

    def frames_found(self) -> list[str]:
        parents = self._parents()
        return sorted(set(parents) | set(parents.values()))

    def _chain(self, frame: str) -> list[str]:
        parents, chain = self._parents(), [frame]
        while chain[-1] in parents and len(chain) < 1000:
            chain.append(parents[chain[-1]])
        return chain

    def _check_tf(self) -> None:
        up_cam, up_fixed = self._chain(self.camera_frame), self._chain(self.fixed_frame)
        if not self._connected():
            tf_topics = [t for t in (self.plan.tf, self.plan.tf_static) if t] or ["no /tf or /tf_static topic"]
            raise BagError(
                f"TF never connects {self.fixed_frame!r} to the camera frame {self.camera_frame!r} "
                f"(camera chain: {' -> '.join(up_cam)}; {self.fixed_frame!r} chain: {' -> '.join(up_fixed)}). "
                f"Frames found in {', '.join(tf_topics)}: {self.frames_found() or '(none)'}. "
                "Set --fixed-frame (e.g. odom) or record the missing transforms."
            )

    def static_camera(self) -> StaticCamera:
        """The static transforms above the camera composed into ``T_base_camera`` (for ``hello``)."""
        statics = {s.child: s for s in self.static}
        frame, T = self.camera_frame, np.eye(4)
        while frame in statics and frame not in self.dynamic_edges:
            s = statics[frame]
            T = compose(s.T, T)
            frame = s.parent
        if frame == self.camera_frame:
            raise BagError(
                f"camera frame {self.camera_frame!r} has no static transform to a robot frame on /tf_static; "
                "the service needs T_base_camera (a camera on a moving joint is not supported)"
            )
        return StaticCamera(frame, self.camera_frame, T)

    # ------------------------------------------------------------------ the stream
    def assembler(self) -> FrameAssembler:
        return FrameAssembler(
            self.intrinsics,
            self.fixed_frame,
            self.camera_frame,
            self.static,
            self.slop_ns,
            self.wait_ns,
            self.stats,
            depth_topic=self.plan.depth,
            use_detections=self.plan.detections is not None,
        )

    def frames(self) -> Iterator[BagFrame]:
        """Every depth image in stamp order, paired and posed (or with a ``drop_reason``)."""
        asm = self.assembler()
        names = ["depth", "tf"] + [n for n in ("color", "detections") if getattr(self.plan, n)]
        for name, _, msg in self._messages(*names):
            yield from asm.push(name, msg)
        yield from asm.flush()


class FrameAssembler:
    """Messages in (``push("depth"|"color"|"detections"|"tf", msg)``), posed frames out.

    Shared by the bag reader and the live bridge. A depth image is released once the stream's clock
    (the newest header stamp seen on any input) is ``wait_ns`` past its stamp, or at :meth:`flush`.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        fixed_frame: str,
        camera_frame: str,
        static: list[TFSample],
        slop_ns: int,
        wait_ns: int,
        stats: BagStats | None = None,
        depth_topic: str = "depth",
        use_detections: bool = False,
    ) -> None:
        self.intrinsics = intrinsics
        self.fixed_frame, self.camera_frame = fixed_frame, camera_frame
        self.slop_ns, self.wait_ns = slop_ns, wait_ns
        self.stats = stats or BagStats()
        self.depth_topic = depth_topic
        self.use_detections = use_detections
        self.tf = TransformBuffer(cache_ns=30_000_000_000)
        for s in static:
            self.add_static(s)
        self._pending: list[tuple[int, Any]] = []  # depth messages, by stamp
        self._colors: deque[tuple[int, Any]] = deque()
        self._detections: dict[int, str] = {}
        self._new_tf: list[TFSample] = []
        self.clock = -1
        self._index = 0

    def add_static(self, s: TFSample) -> None:
        with contextlib.suppress(InputError):  # the same edge published again on /tf_static
            self.tf.add(s.parent, s.child, 0, s.T, static=True)

    def push(self, name: str, msg: Any) -> list[BagFrame]:
        """Take one message; return the frames it made ready."""
        if name == "tf":
            for s in tf_samples(msg, static=False):
                try:
                    self.tf.add(s.parent, s.child, s.stamp_ns, s.T)
                except InputError:
                    continue  # an edge that is also static: the static one stands
                self._new_tf.append(s)
                self.clock = max(self.clock, s.stamp_ns)
        elif name == "tf_static":
            for s in tf_samples(msg, static=True):
                self.add_static(s)
        elif name == "depth":
            self.stats.depth_images += 1
            st = stamp_ns(msg.header)
            bisect.insort(self._pending, (st, msg), key=lambda p: p[0])
            self.clock = max(self.clock, st)
        elif name == "color":
            self.stats.color_images += 1
            st = stamp_ns(msg.header)
            self._colors.append((st, msg))
            self.clock = max(self.clock, st)
        elif name == "detections":
            text = str(msg.data)
            self._detections[_peek_stamp(text)[0]] = text
        else:
            raise ValueError(f"unknown input {name!r}")
        out = []
        while self._pending and self._pending[0][0] + self.wait_ns <= self.clock:
            out.append(self._release())
        return out

    def flush(self) -> list[BagFrame]:
        out = [self._release() for _ in range(len(self._pending))]
        self.stats.color_without_depth += len(self._colors)
        self._colors.clear()
        return out

    def _release(self) -> BagFrame:
        stamp, depth_msg = self._pending.pop(0)
        frame = self._frame(self._index, stamp, depth_msg)
        self._new_tf = []
        self._index += 1
        return frame

    def _frame(self, index: int, stamp: int, depth_msg: Any) -> BagFrame:
        colors = self._colors
        while colors and colors[0][0] < stamp - self.slop_ns:
            colors.popleft()
            self.stats.color_without_depth += 1
        color = color_blob = None
        best = min(colors, key=lambda c: abs(c[0] - stamp), default=None)
        if best is not None and abs(best[0] - stamp) <= self.slop_ns:
            colors.remove(best)
            color, color_blob = _color(best[1])
        try:
            depth = depth_from_message(depth_msg)
        except RosConversionError as exc:
            raise BagError(f"{self.depth_topic}: {exc}") from exc
        K = self.intrinsics
        if depth.shape != (K.height, K.width):
            raise BagError(
                f"{self.depth_topic} images are {depth.shape[1]}x{depth.shape[0]} but the camera info "
                f"says {K.width}x{K.height}: use depth aligned to that camera or its own camera_info"
            )
        det = items = None
        reason = ""
        if self.use_detections:
            found = self._detections
            key = min(found, key=lambda s: abs(s - stamp), default=None)
            if key is not None and abs(key - stamp) <= self.slop_ns:
                text = found.pop(key)
                _, det = detections_from_json(text, K)
                items = _peek_stamp(text)[1]
            else:
                reason = "no_detections"
            for old in [s for s in found if s < stamp - self.slop_ns]:
                del found[old]
        T = None
        try:
            T = self.tf.lookup(self.fixed_frame, self.camera_frame, stamp)
        except ExtrapolationError:
            reason = reason or "no_tf_at_stamp"
        except FramesNotConnectedError:
            reason = reason or "tf_not_connected"
        frame = BagFrame(index, stamp, depth, color, color_blob, det, items, T, list(self._new_tf), reason)
        if reason:
            self.stats.drop(reason)
        else:
            self.stats.frames += 1
        return frame


def _peek_stamp(text: str) -> tuple[int, list[dict[str, Any]]]:
    import json

    try:
        doc = json.loads(text)
        return int(doc["stamp_ns"]), list(doc["detections"])
    except (ValueError, KeyError, TypeError) as exc:
        raise BagError(f"edge detections must be JSON {{stamp_ns, detections}}: {exc}") from exc


def _color(msg: Any) -> tuple[NDArray[np.uint8], tuple[str, bytes] | None]:
    """Decoded BGR, and the original bytes when they can go to the service as they are."""
    img = color_from_message(msg)
    if hasattr(msg, "format"):
        fmt = str(msg.format).lower()
        kind = "png" if "png" in fmt else "jpeg" if ("jpeg" in fmt or "jpg" in fmt) else None
        if kind is not None:
            return img, (kind, bytes(msg.data))
    return img, None
