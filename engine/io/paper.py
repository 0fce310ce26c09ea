"""The source paper's saved map: ``semantic_rectangles.yaml`` (its 6 landmarks) and
``semantic_markers.yaml`` (its raw accepted depth points, one ``visualization_msgs/Marker`` each).

The raw points carry no acquisition time (every stamp is the save time), so they are replayed in
the file's order: consecutive points of one class are cut into small observations, one per frame,
and fed to the registrar like a robot's stream would be.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from engine.classes import canonical_class
from engine.errors import InputError, MapFormatError, ObservationRejected, RejectReason
from engine.footprint import Footprint
from engine.observation import Observation, ObservationConfig, observation_from_points
from engine.registration import Landmark, LandmarkState, Registrar, RegistrarConfig
from engine.stamps import to_ns
from engine.transforms import quaternion_to_matrix

_CUBE, _TEXT = 1, 9


def _markers(path: str | Path) -> list[dict[str, Any]]:
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise MapFormatError(f"cannot read {p}: {exc}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("markers"), list):
        raise MapFormatError(f"{p}: expected a mapping with a 'markers' list (a MarkerArray dump)")
    frame = doc.get("frame_id", "map")
    if frame != "map":
        raise MapFormatError(f"{p}: markers are in frame {frame!r}; only 'map' is supported")
    return list(doc["markers"])


def _xyz(d: dict[str, Any]) -> tuple[float, float, float]:
    return float(d["x"]), float(d["y"]), float(d["z"])


@dataclass(frozen=True)
class ImportedLandmark:
    """A landmark from another system, with the label it had there (e.g. ``door_1``)."""

    label: str
    landmark: Landmark


def load_paper_rectangles(path: str | Path) -> list[ImportedLandmark]:
    """The paper's final landmarks: one per CUBE marker, labelled by the TEXT marker above it."""
    markers = _markers(path)
    texts = [m for m in markers if m.get("type") == _TEXT]
    out: list[ImportedLandmark] = []
    try:
        for m in (m for m in markers if m.get("type") == _CUBE):
            x, y, z = _xyz(m["pose"]["position"])
            o = m["pose"]["orientation"]
            R = quaternion_to_matrix([o["x"], o["y"], o["z"], o["w"]])
            yaw = math.atan2(R[1, 0], R[0, 0])
            sx, sy, sz = _xyz(m["scale"])
            label = next(
                (
                    str(t.get("text", ""))
                    for t in texts
                    if math.isclose(_xyz(t["pose"]["position"])[0], x, abs_tol=1e-6)
                    and math.isclose(_xyz(t["pose"]["position"])[1], y, abs_tol=1e-6)
                ),
                "",
            )
            if not label:
                raise MapFormatError(f"{path}: CUBE marker {m.get('id')} has no TEXT label at its position")
            fp = Footprint.from_cv(x, y, sx, sy, math.degrees(yaw))
            stamp = 0
            lm = Landmark(
                id=len(out) + 1,
                class_name=canonical_class(label),
                state=LandmarkState.CONFIRMED,
                footprint=fp,
                z_min=z - sz / 2,
                z_max=z + sz / 2,
                centroid=(x, y, z),
                confidence=1.0,
                n_observations=1,
                n_missed=0,
                first_seen_ns=stamp,
                last_seen_ns=stamp,
                mean_score=1.0,
            )
            out.append(ImportedLandmark(label, lm))
    except (KeyError, TypeError, ValueError) as exc:
        raise MapFormatError(f"{path}: malformed marker: {exc!r}") from exc
    return out


@dataclass(frozen=True)
class MarkerPoint:
    """One raw semantic point: class (canonical), original ``ns``, marker id, map position, stamp."""

    class_name: str
    ns: str
    marker_id: int
    position: tuple[float, float, float]
    stamp_ns: int


def load_paper_markers(path: str | Path) -> list[MarkerPoint]:
    """The raw points, in file order."""
    out = []
    try:
        for m in _markers(path):
            stamp = m.get("header", {}).get("stamp", {"sec": 0, "nanosec": 0})
            out.append(
                MarkerPoint(
                    canonical_class(str(m["ns"])), str(m["ns"]), int(m["id"]), _xyz(m["pose"]["position"]), to_ns(stamp)
                )
            )
    except (KeyError, TypeError, ValueError) as exc:
        raise MapFormatError(f"{path}: malformed marker: {exc!r}") from exc
    return out


def observations_from_markers(
    points: Sequence[MarkerPoint], points_per_observation: int = 10, config: ObservationConfig | None = None
) -> tuple[list[Observation], dict[str, int]]:
    """Cut consecutive same-class points into observations; returns them and rejection counts."""
    if points_per_observation < 2:
        raise InputError(f"points_per_observation must be >= 2, got {points_per_observation}")
    cfg = config or ObservationConfig(min_points=3, voxel_m=0.02)
    runs: list[list[MarkerPoint]] = []
    for p in points:
        if runs and runs[-1][0].class_name == p.class_name and len(runs[-1]) < points_per_observation:
            runs[-1].append(p)
        else:
            runs.append([p])
    observations: list[Observation] = []
    rejected: dict[str, int] = {}
    for k, run in enumerate(runs):
        xyz: NDArray[np.float64] = np.array([p.position for p in run])
        try:
            if len(run) < 2:
                raise ObservationRejected(RejectReason.TOO_FEW_POINTS, "single point")
            observations.append(observation_from_points(run[0].class_name, xyz, k, 1.0, None, cfg))
        except ObservationRejected as exc:
            rejected[exc.reason.value] = rejected.get(exc.reason.value, 0) + 1
    return observations, rejected


def register_markers(
    points: Sequence[MarkerPoint], points_per_observation: int = 10, config: RegistrarConfig | None = None
) -> tuple[Registrar, dict[str, Any]]:
    """Replay the raw points through a fresh registrar, one observation per frame. The markers are points on
    objects, not their shapes: the default registrar judges no height rule (``ClassPolicy.max_bottom_m``,
    ``min_top_m``) on them."""
    observations, rejected = observations_from_markers(points, points_per_observation)
    reg = Registrar(config or RegistrarConfig().with_all_policies(max_bottom_m=0.0, min_top_m=0.0))
    for k, obs in enumerate(observations):
        reg.step(k, [obs])
    stats = {
        "raw_points": len(points),
        "observations": len(observations),
        "rejected": rejected,
        "landmarks": len(reg.landmarks()),
        "rer": (len(observations) - len(reg.landmarks())) / max(len(observations), 1),
    }
    return reg, stats


def compare_with_paper(ours: Sequence[Landmark], paper: Sequence[ImportedLandmark]) -> list[dict[str, Any]]:
    """For each paper landmark, the nearest of ours of the same class: distance and footprint IoU."""
    rows = []
    used: set[int] = set()
    for item in paper:
        p = item.landmark
        best: Landmark | None = None
        best_d = math.inf
        for lm in ours:
            if lm.class_name != p.class_name or lm.id in used:
                continue
            d = math.hypot(lm.footprint.cx - p.footprint.cx, lm.footprint.cy - p.footprint.cy)
            if d < best_d:
                best, best_d = lm, d
        row: dict[str, Any] = {
            "paper_label": item.label,
            "class": p.class_name,
            "paper_centre": [round(p.footprint.cx, 3), round(p.footprint.cy, 3)],
            "paper_size": [round(p.footprint.length, 3), round(p.footprint.width, 3)],
        }
        if best is not None:
            used.add(best.id)
            row.update(
                semmap_id=best.id,
                semmap_centre=[round(best.footprint.cx, 3), round(best.footprint.cy, 3)],
                semmap_size=[round(best.footprint.length, 3), round(best.footprint.width, 3)],
                centre_distance_m=round(best_d, 3),
                footprint_iou=round(p.footprint.iou(best.footprint), 3),
            )
        rows.append(row)
    return rows
