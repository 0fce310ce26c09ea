"""Reading and writing the landmark database: maps, landmarks (with the registrar's state), history, and
the look-ups the REST API makes (robots, sessions, keys)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, defer

from app.db.models import ApiKeyRow, EvidenceRow, HistoryRow, LandmarkRow, MapRow, RobotRow, SessionRow, utcnow
from engine.occupancy.mapio import OccupancyMap
from engine.registration import Landmark, LandmarkState
from engine.registration.persistence import STATE_VERSION
from engine.registration.serialize import landmark_core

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


# ------------------------------------------------------------------ maps
def map_by_ref(db: Session, ref: str) -> MapRow | None:
    """The map whose id is ``ref`` (ASCII digits) or, failing that, whose name is ``ref``."""
    # ASCII digits only: '¹'.isdigit() is true and int('¹') raises.
    row = db.get(MapRow, int(ref)) if ref.isascii() and ref.isdigit() and len(ref) < 19 else None
    return row if row is not None else map_by_name(db, ref)


def map_by_name(db: Session, name: str) -> MapRow | None:
    return db.scalars(select(MapRow).where(MapRow.name == name)).first()


def map_names(db: Session, limit: int = 20) -> list[str]:
    """The first ``limit`` map names in alphabetical order (for an error that lists what exists)."""
    return list(db.scalars(select(MapRow.name).order_by(MapRow.name).limit(limit)))


def list_maps(db: Session, only_id: int | None = None) -> list[MapRow]:
    """Every map by id, or only map ``only_id`` (a key limited to one map)."""
    q = select(MapRow).order_by(MapRow.id)
    if only_id is not None:
        q = q.where(MapRow.id == only_id)
    return list(db.scalars(q))


def count_confirmed_landmarks(db: Session, map_id: int) -> int:
    n = db.scalar(
        select(func.count())
        .select_from(LandmarkRow)
        .where(LandmarkRow.map_id == map_id, LandmarkRow.state == "confirmed")
    )
    return int(n or 0)


def add_map(db: Session, name: str, description: str = "") -> MapRow:
    """A new map without a grid (the caller commits)."""
    row = MapRow(name=name, description=description)
    db.add(row)
    return row


def import_map_grid(db: Session, name: str, grid: OccupancyMap, description: str = "") -> MapRow:
    """The map called ``name`` with ``grid`` as its occupancy grid: created if new, its grid replaced (and its
    description, where one is given) if not. The caller commits."""
    row = map_by_name(db, name)
    if row is None:
        row = add_map(db, name, description)
    elif description:
        row.description = description
    set_map_grid(row, grid)
    return row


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
    row.drawn = lm.drawn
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
                "drawn": [r.cx, r.cy, r.length, r.width, r.yaw, r.z_min, r.z_max] if r.drawn else None,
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
        if before is not None and row.state == "deleted" and before["state"] != "deleted":
            delete_evidence(db, row.id)  # a false positive's pictures go with it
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
    if reason in ("relabelled", "verified", "deleted", "split", "added", "reshaped"):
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
    """A stored landmark as the REST API sends it: the shared landmark JSON
    (:func:`engine.registration.serialize.landmark_core`, ``id`` the database's) with the stored fields;
    ``map`` (its map's name) where ``map_name`` is given."""
    out: dict[str, Any] = {
        **landmark_core(row),
        "map_id": row.map_id,
        "engine_id": row.engine_id,
        "detected_class": row.detected_class,
        "verified": row.verified,
        "drawn": row.drawn,
        "height": row.z_max - row.z_min,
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


def history_json(h: HistoryRow) -> dict[str, Any]:
    """One history row; ``detail`` is always a map (a stored non-map value comes back as ``{"value": ...}``)."""
    return {
        "id": h.id,
        "at": h.at,
        "stamp_ns": h.stamp_ns,
        "kind": h.kind,
        "actor": h.actor,
        "session_id": h.session_id,
        "detail": h.detail if isinstance(h.detail, dict) else {"value": h.detail},
    }


def landmark_detail_json(row: LandmarkRow) -> dict[str, Any]:
    """:func:`landmark_json` with the landmark's whole history, oldest first."""
    return {**landmark_json(row), "history": [history_json(h) for h in row.history]}


def find_landmarks(
    db: Session,
    map_id: int,
    *,
    classes: Sequence[str] = (),
    state: str | None = "confirmed",
    bbox: tuple[float, float, float, float] | None = None,
    min_confidence: float | None = None,
    since_ns: int | None = None,
) -> list[LandmarkRow]:
    """A map's landmarks by id: of ``classes`` (all when empty), in ``state`` (every state when None), with the
    footprint centre inside ``bbox`` ``(xmin, ymin, xmax, ymax)`` metres, ``confidence >= min_confidence``,
    last seen at or after ``since_ns``."""
    q = select(LandmarkRow).where(LandmarkRow.map_id == map_id)
    if classes:
        q = q.where(LandmarkRow.class_name.in_(classes))
    if state is not None:
        q = q.where(LandmarkRow.state == state)
    if bbox is not None:
        x0, y0, x1, y1 = bbox
        q = q.where(LandmarkRow.cx.between(x0, x1), LandmarkRow.cy.between(y0, y1))
    if min_confidence is not None:
        q = q.where(LandmarkRow.confidence >= min_confidence)
    if since_ns is not None:
        q = q.where(LandmarkRow.last_seen_ns >= since_ns)
    return list(db.scalars(q.order_by(LandmarkRow.id)))


def set_landmark_notes(row: LandmarkRow, notes: str, actor: str) -> None:
    """Replace the operator's notes, with a ``notes`` history row (the caller commits)."""
    # ``before`` / ``after`` are maps in every history row (an engine row's hold the footprint).
    detail = {"before": {"notes": row.notes}, "after": {"notes": notes}}
    row.history.append(HistoryRow(kind="notes", actor=actor[:120], detail=detail))
    row.notes = notes


def add_correction_note(row: LandmarkRow, note: str, actor: str) -> None:
    """Why an operator corrected the landmark: a ``note`` history row beside the correction's own (the caller
    commits, in the correction's transaction)."""
    row.history.append(HistoryRow(kind="note", actor=actor[:120], detail={"note": note}))


# ------------------------------------------------------------------ evidence (camera crops)
def list_evidence(db: Session, landmark_id: int) -> list[EvidenceRow]:
    """A landmark's crops, best (highest weight) first, without loading their JPEG bytes."""
    q = select(EvidenceRow).options(defer(EvidenceRow.jpeg)).where(EvidenceRow.landmark_id == landmark_id)
    return list(db.scalars(q.order_by(EvidenceRow.weight.desc(), EvidenceRow.id)))


def delete_evidence(db: Session, landmark_id: int) -> None:
    db.execute(delete(EvidenceRow).where(EvidenceRow.landmark_id == landmark_id))


def evidence_json(row: EvidenceRow) -> dict[str, Any]:
    """One crop as ``GET /landmarks/{id}/evidence`` lists it (``url``: the JPEG, on this service)."""
    return {
        "n": row.id,
        "stamp_ns": row.stamp_ns,
        "robot_id": row.robot_id,
        "score": round(row.score, 4),
        "weight": round(row.weight, 4),
        "width": row.width,
        "height": row.height,
        "created_at": row.created_at,
        "url": f"/api/v1/landmarks/{row.landmark_id}/evidence/{row.id}.jpg",
    }


# ------------------------------------------------------------------ robots, sessions, keys
def list_robots(db: Session) -> list[RobotRow]:
    return list(db.scalars(select(RobotRow).order_by(RobotRow.id)))


def list_sessions(
    db: Session, *, robot_id: str | None = None, map_id: int | None = None, scope_map_id: int | None = None
) -> list[SessionRow]:
    """Mapping sessions by id: of ``robot_id`` (every robot when empty), on ``map_id``, and only on
    ``scope_map_id`` (the map a key is limited to) where one is given."""
    q = select(SessionRow).order_by(SessionRow.id)
    if scope_map_id is not None:
        q = q.where(SessionRow.map_id == scope_map_id)
    if robot_id:
        q = q.where(SessionRow.robot_id == robot_id)
    if map_id is not None:
        q = q.where(SessionRow.map_id == map_id)
    return list(db.scalars(q))


def list_keys(db: Session) -> list[ApiKeyRow]:
    """Every API key by id, revoked ones included (only their hashes are stored)."""
    return list(db.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)))


LIVE_STATES = (LandmarkState.CONFIRMED.value,)
