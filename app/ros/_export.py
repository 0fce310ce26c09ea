"""Landmarks in ROS-native forms: ``vision_msgs/Detection3DArray``, ``visualization_msgs/MarkerArray``,
the source paper's ``semantic_rectangles.yaml``, a rosbag2 holding the two arrays, map_server files.

Landmark *records* are dicts with the REST API's field names (``id``, ``class_name``, ``footprint``
``{cx, cy, length, width, yaw}``, ``z_min``, ``z_max``, ``confidence``...): what
``GET /api/v1/maps/{map}/landmarks`` returns and what the offline replay writes to ``landmarks.json``.
A box is the footprint rectangle extruded over the height range, yawed about z, in the map frame.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from app.ros._types import to_dict, to_ros, typestore
from engine.classes import RVIZ_CLASS_COLORS
from engine.errors import InputError
from engine.registration.serialize import landmark_core
from engine.stamps import to_ros_time

MARKERS_TOPIC = "/semmap/landmarks/markers"
DETECTIONS3D_TOPIC = "/semmap/landmarks/detections"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"

_CUBE, _LINE_STRIP, _TEXT, _DELETEALL = 1, 4, 9, 3


def landmark_record(lm: Any) -> dict[str, Any]:
    """The REST-shaped record of an :class:`engine.registration.Landmark`: the shared landmark JSON
    (:func:`engine.registration.serialize.landmark_core`) with the registrar's counters."""
    return {
        **landmark_core(lm),
        "detected_class": lm.detected_class or lm.class_name,
        "verified": bool(lm.verified),
        "height": float(lm.z_max - lm.z_min),
        "centroid": [float(v) for v in lm.centroid],
        "mean_score": float(lm.mean_score),
        "n_observations": int(lm.n_observations),
        "n_missed": int(lm.n_missed),
        "first_seen_ns": int(lm.first_seen_ns),
        "last_seen_ns": int(lm.last_seen_ns),
    }


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """Records from a ``landmarks.json`` (the offline replay's ``{"landmarks": [...]}``) or a saved
    REST answer (a list)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read landmarks from {p}: {exc}") from exc
    items = doc.get("landmarks") if isinstance(doc, dict) else doc
    if not isinstance(items, list):
        raise InputError(f"{p}: expected a list of landmarks or {{'landmarks': [...]}}")
    for i, r in enumerate(items):
        if not isinstance(r, dict) or not {"id", "class_name", "footprint", "z_min", "z_max"} <= set(r):
            raise InputError(f"{p}: landmark {i} needs id, class_name, footprint, z_min, z_max")
    return list(items)


def _yaw_quaternion(yaw: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def _box(r: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
    fp = r["footprint"]
    z0, z1 = float(r["z_min"]), float(r["z_max"])
    pose = {
        "position": {"x": float(fp["cx"]), "y": float(fp["cy"]), "z": (z0 + z1) / 2},
        "orientation": _yaw_quaternion(float(fp["yaw"])),
    }
    return pose, {"x": float(fp["length"]), "y": float(fp["width"]), "z": max(z1 - z0, 1e-3)}


def _header(frame_id: str, stamp_ns: int) -> dict[str, Any]:
    return {"stamp": to_ros_time(stamp_ns), "frame_id": frame_id}


def detection3d_array(records: Sequence[Mapping[str, Any]], frame_id: str = "map", stamp_ns: int = 0) -> dict[str, Any]:
    """A ``vision_msgs/Detection3DArray`` dict: one Detection3D per landmark (``id`` = landmark id,
    ``results[0].hypothesis`` = class and confidence, ``bbox`` = the box)."""
    header = _header(frame_id, stamp_ns)
    dets = []
    for r in records:
        pose, size = _box(r)
        hyp = {"class_id": str(r["class_name"]), "score": float(r.get("confidence", 1.0))}
        dets.append(
            {
                "header": header,
                "results": [{"hypothesis": hyp, "pose": {"pose": pose, "covariance": [0.0] * 36}}],
                "bbox": {"center": pose, "size": size},
                "id": str(r["id"]),
            }
        )
    return {"header": header, "detections": dets}


def marker_array(
    records: Sequence[Mapping[str, Any]], frame_id: str = "map", stamp_ns: int = 0, clear: bool = False
) -> dict[str, Any]:
    """A ``visualization_msgs/MarkerArray`` dict: per landmark a translucent CUBE (ns
    ``semmap_landmarks``, id = landmark id) and a TEXT label above it (ns ``semmap_labels``).
    ``clear`` puts a DELETEALL first (the bridge republishes the whole set)."""
    header = _header(frame_id, stamp_ns)
    markers: list[dict[str, Any]] = [{"header": header, "action": _DELETEALL}] if clear else []
    for r in records:
        pose, size = _box(r)
        rgb = RVIZ_CLASS_COLORS.get(str(r["class_name"]), (0.6, 0.6, 0.6))
        markers.append(
            {
                "header": header,
                "ns": "semmap_landmarks",
                "id": int(r["id"]),
                "type": _CUBE,
                "action": 0,
                "pose": pose,
                "scale": size,
                "color": {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": 0.6},
            }
        )
        above = {**pose, "position": {**pose["position"], "z": float(r["z_max"]) + 0.25}}
        markers.append(
            {
                "header": header,
                "ns": "semmap_labels",
                "id": int(r["id"]),
                "type": _TEXT,
                "action": 0,
                "pose": {**above, "orientation": _yaw_quaternion(0.0)},
                "scale": {"x": 0.0, "y": 0.0, "z": 0.25},
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": f"{r['class_name']} #{r['id']}",
            }
        )
    return {"markers": markers}


def paper_rectangles(records: Sequence[Mapping[str, Any]], frame_id: str = "map") -> dict[str, Any]:
    """The paper's ``semantic_rectangles.yaml`` document: per landmark a closed LINE_STRIP outline at
    the bottom (ns ``semantic_rectangles``), a CUBE (``semantic_rectangles_filled``: footprint x
    height, yawed) and a TEXT with the class name 0.45 m above the cube's centre
    (``semantic_rectangles_text``), ids counting up from 0 as the paper's tool writes them."""
    markers: list[dict[str, Any]] = []
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _yaw_quaternion(0.0)}
    for r in records:
        pose, size = _box(r)
        fp = r["footprint"]
        rgb = RVIZ_CLASS_COLORS.get(str(r["class_name"]), (0.6, 0.6, 0.6))
        color = {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": 1.0}
        c, s = math.cos(float(fp["yaw"])), math.sin(float(fp["yaw"]))
        hl, hw = float(fp["length"]) / 2, float(fp["width"]) / 2
        z0 = float(r["z_min"])
        corners = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)]
        points = [
            {"x": float(fp["cx"]) + c * u - s * v, "y": float(fp["cy"]) + s * u + c * v, "z": z0} for u, v in corners
        ]
        base = len(markers)
        markers.append(
            {"ns": "semantic_rectangles", "id": base, "type": _LINE_STRIP, "action": 0, "pose": identity,
             "scale": {"x": 0.05, "y": 0.0, "z": 0.0}, "color": color, "text": "", "points": points}
        )  # fmt: skip
        markers.append(
            {"ns": "semantic_rectangles_filled", "id": base + 1, "type": _CUBE, "action": 0, "pose": pose,
             "scale": size, "color": color, "text": ""}
        )  # fmt: skip
        text_pose = {
            "position": {**pose["position"], "z": pose["position"]["z"] + 0.45},
            "orientation": identity["orientation"],
        }
        markers.append(
            {"ns": "semantic_rectangles_text", "id": base + 2, "type": _TEXT, "action": 0, "pose": text_pose,
             "scale": {"x": 0.0, "y": 0.0, "z": 0.3}, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
             "text": str(r["class_name"])}
        )  # fmt: skip
    return {"frame_id": frame_id, "markers": markers}


def write_bag(
    path: str | Path,
    messages: Sequence[tuple[str, str, Mapping[str, Any], int]],
    storage: str = "mcap",
) -> Path:
    """A rosbag2 at ``path`` (must not exist) with ``(topic, msgtype, fields, stamp_ns)`` messages."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
    if storage not in plugins:
        raise InputError(f"bag storage {storage!r} unknown; expected one of {sorted(plugins)}")
    store = typestore()
    out = Path(path)
    if out.exists():
        raise InputError(f"{out} exists already; rosbags writes new bags only")
    with Writer(out, version=9, storage_plugin=plugins[storage]) as writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, fields, stamp in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(conns[topic], int(stamp), store.serialize_cdr(to_ros(msgtype, fields, store), msgtype))
    return out


def write_exports(
    records: Sequence[Mapping[str, Any]],
    out_dir: str | Path,
    frame_id: str = "map",
    stamp_ns: int = 0,
    storage: str = "mcap",
) -> list[Path]:
    """Write ``detections3d.json/.yaml``, ``markers.json/.yaml``, ``semantic_rectangles.yaml`` and the
    bag ``landmarks_bag/`` (MarkerArray on /semmap/landmarks/markers, Detection3DArray on
    /semmap/landmarks/detections) to ``out_dir``; returns the paths. The dumps are the messages as
    read back from their CDR serialisation, so they hold every field with ROS defaults filled in."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = typestore()
    dets = detection3d_array(records, frame_id, stamp_ns)
    marks = marker_array(records, frame_id, stamp_ns)
    written = []
    for stem, msgtype, fields in (("detections3d", DETECTION3D_ARRAY, dets), ("markers", MARKER_ARRAY, marks)):
        full = to_dict(store.deserialize_cdr(store.serialize_cdr(to_ros(msgtype, fields, store), msgtype), msgtype))
        doc = {"type": msgtype, "message": full}
        for ext, text in (("json", json.dumps(doc, indent=1) + "\n"), ("yaml", yaml.safe_dump(doc, sort_keys=False))):
            p = out / f"{stem}.{ext}"
            p.write_text(text)
            written.append(p)
    p = out / "semantic_rectangles.yaml"
    p.write_text(yaml.safe_dump(paper_rectangles(records, frame_id), sort_keys=False))
    written.append(p)
    bag = out / "landmarks_bag"
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    written.append(
        write_bag(
            bag,
            [(MARKERS_TOPIC, MARKER_ARRAY, marks, stamp_ns), (DETECTIONS3D_TOPIC, DETECTION3D_ARRAY, dets, stamp_ns)],
            storage,
        )
    )
    return written
