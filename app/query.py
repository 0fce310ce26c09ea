"""Plain-words queries against a stored map: the database's landmarks + grid -> engine.query's answer."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.models import LandmarkRow, MapRow
from app.db.store import EventWrite, map_from_row, persist_events, set_map_grid
from engine.footprint import Footprint
from engine.occupancy.mapio import OccupancyMap
from engine.query import QueryEngine


@dataclass(frozen=True)
class StoredLandmark:
    """What the query engine needs of a landmark, with the REST API's id."""

    id: int
    class_name: str
    footprint: Footprint
    z_min: float
    z_max: float
    state: str = "confirmed"
    confidence: float | None = None


class MapQueries:
    """One query engine per service: its distance fields are cached per grid and landmark set."""

    def __init__(self) -> None:
        self.engine = QueryEngine()
        self._grids: dict[int, tuple[datetime, OccupancyMap]] = {}
        self._lock = threading.Lock()

    def grid(self, row: MapRow) -> OccupancyMap | None:
        with self._lock:
            hit = self._grids.get(row.id)
            if hit is not None and hit[0] == row.updated_at:
                return hit[1]
        grid = map_from_row(row)
        if grid is not None:
            with self._lock:
                self._grids[row.id] = (row.updated_at, grid)
        return grid

    def answer(
        self,
        db: Session,
        row: MapRow,
        text: str,
        start_xy: tuple[float, float] | None = None,
        robot_id: str | None = None,
        robots: dict[str, Any] | None = None,
        count: int | None = None,
    ) -> dict[str, Any]:
        from engine.errors import InputError

        grid = self.grid(row)
        if grid is None:
            raise InputError(f"map {row.name!r} has no occupancy grid: import one before asking for routes")
        rows = list(
            db.scalars(select(LandmarkRow).where(LandmarkRow.map_id == row.id, LandmarkRow.state == "confirmed"))
        )
        version = db.scalar(select(func.max(LandmarkRow.updated_at)).where(LandmarkRow.map_id == row.id))
        lms = [
            StoredLandmark(r.id, r.class_name, r.footprint, r.z_min, r.z_max, confidence=r.confidence)
            for r in rows
        ]
        out = self.engine.answer(
            text, lms, grid, start_xy, robot_id, robots, count, landmarks_version=f"{row.id}:{len(rows)}:{version}"
        )
        out["map"] = {"id": row.id, "name": row.name}
        return out


def import_map_files(
    db: Session, yaml_path: str | Path, name: str, rectangles: str | Path | None = None, description: str = ""
) -> tuple[MapRow, int]:
    """A map_server map (and optionally the paper's ``semantic_rectangles.yaml`` landmarks) into the database.

    Landmarks from another system become confirmed landmarks with a box-shaped point set, like
    :meth:`Registrar.seed`, so a robot that maps the floor later continues from them. Returns the map
    row and how many landmarks were added (a re-import replaces the grid and adds no duplicates: the
    landmarks are only added to a map that has none).
    """
    from engine.io.paper import load_paper_rectangles
    from engine.registration import Registrar

    grid = OccupancyMap.load(yaml_path)
    row = db.scalars(select(MapRow).where(MapRow.name == name)).first()
    if row is None:
        row = MapRow(name=name, description=description)
        db.add(row)
    set_map_grid(row, grid)
    db.flush()
    added = 0
    if rectangles is not None:
        existing = db.scalar(select(func.count()).select_from(LandmarkRow).where(LandmarkRow.map_id == row.id))
        if not existing:
            imported = load_paper_rectangles(rectangles)
            reg = Registrar()
            reg.seed([i.landmark for i in imported])
            writes = [
                EventWrite("created", lm, f"imported:{i.label}", 0, reg.landmark_record(lm.id))
                for lm, i in zip(reg.landmarks(), imported, strict=True)
            ]
            persist_events(db, row.id, None, writes, actor=f"import:{Path(rectangles).name}")
            added = len(writes)
    return row, added
