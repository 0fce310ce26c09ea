"""The service places door landmarks on its map's occupancy grid (in-process Service, real SQLite)."""

from __future__ import annotations

from pathlib import Path

from app.db.models import MapRow
from app.db.store import set_map_grid
from app.service import Service
from app.settings import Settings
from engine.occupancy import OccupancyMap
from tests.engine.helpers import door_jamb, doorway_map


def _service(tmp_path: Path, **kw: object) -> tuple[Service, int]:
    svc = Service(Settings(database_url=f"sqlite:///{tmp_path / 'semmap.db'}", viewer=False, **kw))  # type: ignore[arg-type]
    with svc.sessions.begin() as db:
        row = MapRow(name="floor", description="")
        set_map_grid(row, doorway_map())
        db.add(row)
        db.flush()
        map_id = row.id
    return svc, map_id


def test_a_map_worker_places_doors_on_its_grid_and_follows_a_new_one(tmp_path: Path) -> None:
    svc, map_id = _service(tmp_path)
    worker = svc.map_worker(map_id)
    assert worker.registrar.doorways is not None
    for k in range(6):  # only the west jamb of the 1 m doorway at x 3.0-4.0 is seen
        worker.registrar.step(k, [door_jamb(2.95, k)])
    (door,) = worker.registrar.landmarks()
    assert abs(door.footprint.cx - 3.5) < 0.08
    # The grid is replaced by one without the doorway (the wall closed): the door stays where it was seen.
    closed = doorway_map()
    rows = slice(round((2 - 0.075) / 0.05), round((2 + 0.075) / 0.05))
    closed.data[rows, 60:80] = 100
    svc.map_grid_changed(map_id, OccupancyMap(closed.data, 0.05, (0.0, -2.0, 0.0)))
    (door,) = worker.registrar.landmarks()
    assert abs(door.footprint.cx - 2.95) < 0.05


def test_doorways_can_be_turned_off(tmp_path: Path) -> None:
    svc, map_id = _service(tmp_path, registrar_doorways=False)
    assert svc.map_worker(map_id).registrar.doorways is None
