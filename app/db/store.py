"""Reading and writing the landmark database: maps, landmarks (with the registrar's state), history."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import HistoryRow, LandmarkRow, MapRow, utcnow
from engine.occupancy.mapio import OccupancyMap
from engine.registration import Landmark, LandmarkState
from engine.registration.registrar import STATE_VERSION

# A landmark's history gets an "updated" row only when it moved or changed size this much, or this
# long after the last one: a 30 Hz stream updates every landmark in view on every frame.
HISTORY_MOVE_M = 0.05
HISTORY_EVERY_NS = 30_000_000_000


def map_from_row(row: MapRow) -> OccupancyMap | None:
    if row.cells is None or row.resolution is None:
        return None
    data = np.frombuffer(row.cells, dtype=np.int8).reshape(row.height, row.width).copy()
    return OccupancyMap(
        data,
        row.resolution,
        (row.origin_x, row.origin_y, row.origin_yaw),
        row.occupied_thresh,
        row.free_thresh,
        row.frame_id,
    )


def set_map_grid(row: MapRow, grid: OccupancyMap) -> None:
    row.cells = np.ascontiguousarray(grid.data, dtype=np.int8).tobytes()
    row.resolution = float(grid.resolution)
    row.origin_x, row.origin_y, row.origin_yaw = (float(v) for v in grid.origin)
    row.width, row.height = grid.width, grid.height
    row.occupied_thresh, row.free_thresh = float(grid.occupied_thresh), float(grid.free_thresh)
    row.frame_id = grid.frame_id


def _blob(a: Any) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _footprint_fields(lm: Landmark) -> dict[str, float]:
    fp = lm.footprint
    return {"cx": fp.cx, "cy": fp.cy, "length": fp.length, "width": fp.width, "yaw": fp.yaw}


def apply_snapshot(row: LandmarkRow, lm: Landmark) -> None:
    """Copy a registrar snapshot's visible fields onto the row."""
    for key, value in _footprint_fields(lm).items():
        setattr(row, key, float(value))
    row.class_name = lm.class_name
    row.detected_class = lm.detected_class or lm.class_name
    row.state = lm.state.value
    row.verified = lm.verified
    row.z_min, row.z_max = float(lm.z_min), float(lm.z_max)
    row.confidence = float(lm.confidence)
    row.mean_score = float(lm.mean_score)
    row.n_observations, row.n_missed = int(lm.n_observations), int(lm.n_missed)
    row.first_seen_ns, row.last_seen_ns = int(lm.first_seen_ns), int(lm.last_seen_ns)


def apply_record(row: LandmarkRow, rec: dict[str, Any], points: bool = True) -> None:
    """Copy the registrar's state (log-odds, sums; with ``points`` the fused points too) onto the row."""
    if points or row.points is None:
        row.points = _blob(rec["points"])
        row.weights = _blob(rec["weights"])
    row.logodds = float(rec["logodds"])
    row.score_sum = float(rec["score_sum"])
    row.view_x, row.view_y = (float(v) for v in rec["view_sum"])


def registrar_state(rows: Iterable[LandmarkRow]) -> dict[str, Any]:
    """The :meth:`Registrar.from_state` input for a map's stored landmarks."""
    items = []
    top = 0
    for r in rows:
        top = max(top, r.engine_id)
        items.append(
            {
                "id": r.engine_id,
                "class_name": r.detected_class,
                "state": r.state,
                "logodds": r.logodds,
                "n_observations": r.n_observations,
                "n_missed": r.n_missed,
                "first_seen_ns": r.first_seen_ns,
                "last_seen_ns": r.last_seen_ns,
                "score_sum": r.score_sum,
                "view_sum": (r.view_x, r.view_y),
                "points": np.frombuffer(r.points, "<f4").astype(np.float64).reshape(-1, 3),
                "weights": np.frombuffer(r.weights, "<f4").astype(np.float64),
                "label": r.class_name if r.class_name != r.detected_class else None,
                "pinned": r.verified,
            }
        )
    return {"version": STATE_VERSION, "next_landmark_id": top + 1, "landmarks": items}


def load_map_landmarks(db: Session, map_id: int) -> list[LandmarkRow]:
    return list(db.scalars(select(LandmarkRow).where(LandmarkRow.map_id == map_id).order_by(LandmarkRow.engine_id)))


@dataclass
class EventWrite:
    """One registrar event to persist with the landmark's registrar state (``record``). The scalar state
    (log-odds, score and view sums) is written every time, consistent with the counts and footprint;
    the fused points (``points``) only when due: they are the bulk of the bytes."""

    kind: str
    landmark: Landmark
    reason: str
    stamp_ns: int
    record: dict[str, Any] | None
    points: bool = True


def persist_events(
    db: Session,
    map_id: int,
    session_id: int | None,
    writes: Sequence[EventWrite],
    actor: str = "engine",
) -> dict[int, LandmarkRow]:
    """Upsert the landmarks behind ``writes`` and add their history rows. Returns rows by engine id.

    The caller commits. A landmark first seen here without a ``record`` cannot be stored (the
    registrar's state is needed to restore it): the caller always passes one for ``created``.
    """
    if not writes:
        return {}
    ids = sorted({w.landmark.id for w in writes})
    rows = {
        r.engine_id: r
        for r in db.scalars(select(LandmarkRow).where(LandmarkRow.map_id == map_id, LandmarkRow.engine_id.in_(ids)))
    }
    for w in writes:
        lm = w.landmark
        row = rows.get(lm.id)
        before = None
        if row is None:
            if w.record is None:
                continue
            row = LandmarkRow(map_id=map_id, engine_id=lm.id, session_id=session_id)
            db.add(row)
            rows[lm.id] = row
        else:
            before = {**_row_fp(row), "class": row.class_name, "state": row.state}
        apply_snapshot(row, lm)
        if w.record is not None:
            apply_record(row, w.record, w.points)
        row.updated_at = utcnow()
        after = {**_footprint_fields(lm), "class": lm.class_name, "state": lm.state.value}
        kind = _history_kind(w.kind, w.reason)
        if kind == "updated" and before is not None and not _significant(row, before, after, w.stamp_ns):
            continue
        detail: dict[str, Any] = {"reason": w.reason, "after": _rounded(after)}
        if before is not None:
            detail["before"] = _rounded(before)
        row.history.append(
            HistoryRow(session_id=session_id, stamp_ns=int(w.stamp_ns), kind=kind, actor=actor[:120], detail=detail)
        )
    return rows


def _history_kind(kind: str, reason: str) -> str:
    if reason in ("relabelled", "verified", "deleted", "split"):
        return reason
    if reason.startswith("merged"):
        return "merged"
    return kind


def _row_fp(row: LandmarkRow) -> dict[str, float]:
    return {"cx": row.cx, "cy": row.cy, "length": row.length, "width": row.width, "yaw": row.yaw}


def _rounded(d: dict[str, Any]) -> dict[str, Any]:
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in d.items()}


_FOOTPRINT_KEYS = ("cx", "cy", "length", "width")


def last_footprint(row: LandmarkRow) -> tuple[HistoryRow, dict[str, Any]] | None:
    """The newest history row that recorded the landmark's footprint, with that footprint.

    Not every row does: operator notes keep their text, and a database may hold rows whose ``detail``
    (or its ``after``) is not a map at all; those are skipped, never read as a footprint.
    """
    for h in reversed(row.history):
        detail = h.detail
        after = detail.get("after") if isinstance(detail, dict) else None
        if isinstance(after, dict) and all(
            isinstance(after.get(k), int | float) and not isinstance(after.get(k), bool) for k in _FOOTPRINT_KEYS
        ):
            return h, after
    return None


def _significant(row: LandmarkRow, before: dict[str, Any], after: dict[str, Any], stamp_ns: int) -> bool:
    if before["class"] != after["class"] or before["state"] != after["state"]:
        return True
    found = last_footprint(row)
    if found is None:
        return True
    last, ref = found
    moved = math.hypot(after["cx"] - ref["cx"], after["cy"] - ref["cy"])
    grown = max(abs(after["length"] - ref["length"]), abs(after["width"] - ref["width"]))
    return moved >= HISTORY_MOVE_M or grown >= HISTORY_MOVE_M or stamp_ns - last.stamp_ns >= HISTORY_EVERY_NS


def landmark_json(row: LandmarkRow, map_name: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": row.id,
        "map_id": row.map_id,
        "engine_id": row.engine_id,
        "class_name": row.class_name,
        "detected_class": row.detected_class,
        "state": row.state,
        "verified": row.verified,
        "footprint": {"cx": row.cx, "cy": row.cy, "length": row.length, "width": row.width, "yaw": row.yaw},
        "z_min": row.z_min,
        "z_max": row.z_max,
        "height": row.z_max - row.z_min,
        "confidence": row.confidence,
        "mean_score": row.mean_score,
        "n_observations": row.n_observations,
        "n_missed": row.n_missed,
        "first_seen_ns": row.first_seen_ns,
        "last_seen_ns": row.last_seen_ns,
        "notes": row.notes,
        "session_id": row.session_id,
        "created_at": row.created_at,
        "updated_at": row.updated_at,
    }
    if map_name is not None:
        out["map"] = map_name
    return out


LIVE_STATES = (LandmarkState.CONFIRMED.value,)
