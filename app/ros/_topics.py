"""Which topics of a bag (or a live graph) are the colour, depth, camera info, TF and detections.

Detection uses the message types first and the camera naming conventions second (realsense2_camera,
orbbec, image_transport suffixes): depth is an Image/CompressedImage whose topic says ``depth``
(``/camera/depth/image_raw``, ``/camera/aligned_depth_to_color/image_raw``, ``.../compressedDepth``);
colour is one that says ``color``/``rgb``/``image`` and not ``depth``. Explicit topics always win.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from engine.errors import InputError

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"
DETECTIONS_TOPIC = "/semmap/detections"


class TopicError(InputError):
    """The bag lacks a stream semmap needs, or an explicit topic is not in it; lists what it has."""


@dataclass(frozen=True)
class TopicPlan:
    """The topics one replay reads. ``color``/``detections`` may be None (server-side or no detection)."""

    depth: str
    camera_info: str
    color: str | None
    tf: str | None
    tf_static: str | None
    detections: str | None

    def describe(self) -> str:
        parts = [f"depth {self.depth}", f"camera_info {self.camera_info}"]
        parts += [f"colour {self.color}" if self.color else "no colour"]
        parts += [f"tf {self.tf or '-'}", f"tf_static {self.tf_static or '-'}"]
        parts += [f"detections {self.detections}" if self.detections else "no edge detections"]
        return ", ".join(parts)


def _listing(topics: Mapping[str, str]) -> str:
    return "; ".join(f"{t} [{m}]" for t, m in sorted(topics.items())) or "(none)"


def _is_depth(topic: str, msgtype: str) -> bool:
    t = topic.lower()
    if msgtype == COMPRESSED:
        return t.endswith("/compresseddepth")
    return msgtype == IMAGE and "depth" in t and "disparity" not in t


def _is_color(topic: str, msgtype: str) -> bool:
    t = topic.lower()
    if "depth" in t or "infra" in t or "ir/" in t or "disparity" in t:
        return False
    if msgtype == COMPRESSED:
        return t.endswith("/compressed")
    return msgtype == IMAGE


def _rank(topic: str, preferred: tuple[str, ...]) -> tuple[int, int, str]:
    t = topic.lower()
    hit = next((i for i, key in enumerate(preferred) if key in t), len(preferred))
    return (hit, len(t), t)


def _namespace(topic: str) -> str:
    """``/camera/color`` for ``/camera/color/image_raw`` and ``/camera/color/image_raw/compressed``."""
    parts = topic.rstrip("/").split("/")
    if parts[-1] in ("compressed", "compressedDepth"):
        parts = parts[:-1]
    return "/".join(parts[:-1])


def _pick_camera_info(infos: list[str], depth: str, color: str | None) -> str | None:
    if not infos:
        return None
    # the depth topic's own info first; aligned depth is in the colour camera's geometry, so the colour's next
    wanted = [_namespace(depth)] + ([_namespace(color)] if color else [])
    for ns in wanted:
        for info in infos:
            if _namespace(info) == ns:
                return info
    if "aligned" in depth.lower():
        colour_like = [i for i in infos if "color" in i.lower() or "rgb" in i.lower()]
        if colour_like:
            return sorted(colour_like)[0]
    return sorted(infos, key=lambda t: _rank(t, ("depth",)))[0] if len(infos) > 1 else infos[0]


def plan_topics(
    topics: Mapping[str, str],
    depth: str | None = None,
    color: str | None = None,
    camera_info: str | None = None,
    detections: str | None = None,
    no_color: bool = False,
) -> TopicPlan:
    """The replay's topics from ``{topic: msgtype}`` with explicit choices overriding detection.

    Raises :class:`TopicError` (listing every topic and type found) when depth or camera info is
    missing, or an explicit topic is not in the bag or has the wrong type.
    """
    found = _listing(topics)
    for what, name, types in (
        ("--depth-topic", depth, (IMAGE, COMPRESSED)),
        ("--color-topic", color, (IMAGE, COMPRESSED)),
        ("--camera-info-topic", camera_info, (CAMERA_INFO,)),
        ("--detections-topic", detections, (STRING,)),
    ):
        if name is not None:
            if name not in topics:
                raise TopicError(f"{what} {name} is not in the bag; topics found: {found}")
            if topics[name] not in types:
                raise TopicError(f"{what} {name} is {topics[name]}, expected {' or '.join(types)}")
    if depth is None:
        cands = [t for t, m in topics.items() if _is_depth(t, m)]
        if not cands:
            raise TopicError(
                "the bag has no depth images (a sensor_msgs/Image topic with 'depth' in its name, 16UC1 or "
                f"32FC1, or a .../compressedDepth CompressedImage); set --depth-topic. Topics found: {found}"
            )
        # raw before compressed, aligned-to-colour before the depth camera's own geometry
        depth = sorted(cands, key=lambda t: (topics[t] != IMAGE, *_rank(t, ("aligned_depth_to_color", "depth"))))[0]
    if color is None and not no_color:
        cands = [t for t, m in topics.items() if _is_color(t, m)]
        if cands:
            color = sorted(cands, key=lambda t: (topics[t] != IMAGE, *_rank(t, ("color", "rgb", "image"))))[0]
    if no_color:
        color = None
    if camera_info is None:
        infos = [t for t, m in topics.items() if m == CAMERA_INFO]
        camera_info = _pick_camera_info(infos, depth, color)
        if camera_info is None:
            raise TopicError(
                "the bag has no sensor_msgs/CameraInfo topic: the depth images cannot be back-projected "
                f"without intrinsics; record the camera_info topic or set --camera-info-topic. Topics found: {found}"
            )
    if detections is None and topics.get(DETECTIONS_TOPIC) == STRING:
        detections = DETECTIONS_TOPIC
    tf = next((t for t, m in topics.items() if m == TF and t.rstrip("/").endswith("/tf")), None)
    tf_static = next((t for t, m in topics.items() if m == TF and t.rstrip("/").endswith("/tf_static")), None)
    return TopicPlan(depth, camera_info, color, tf, tf_static, detections)
