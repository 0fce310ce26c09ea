"""The 3D view draws from the database and the service's event bus; it never makes a map's engine."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from app.db.models import LandmarkRow, MapRow
from app.service import Service, event_json
from app.settings import Settings
from app.viewer import Viewer
from engine.camera import CameraIntrinsics
from engine.footprint import Footprint
from engine.registration import EventKind, Landmark, LandmarkEvent, LandmarkState
from tests.app.conftest import free_port

K = CameraIntrinsics.from_fov(64, 48, math.radians(60))


def _landmark(engine_id: int, state: LandmarkState, cx: float) -> Landmark:
    return Landmark(engine_id, "bench", state, Footprint(cx, 2.0, 1.2, 0.4, 0.0), 0.0, 0.5, (cx, 2.0, 0.25), 0.9,
                    5, 0, 1, 5, 0.8, "bench")  # fmt: skip


def _stored(map_id: int, engine_id: int, state: str, cx: float) -> LandmarkRow:
    return LandmarkRow(
        map_id=map_id, engine_id=engine_id, class_name="bench", detected_class="bench", state=state, cx=cx, cy=2.0,
        length=1.2, width=0.4, yaw=0.0, z_min=0.0, z_max=0.5, confidence=0.9, first_seen_ns=1, last_seen_ns=5,
        points=b"", weights=b"", logodds=2.0,
    )  # fmt: skip


def _drawn(viewer: Viewer) -> set[str]:
    return {k for k in viewer._handles if not k.endswith("/label")}


def test_the_view_draws_stored_landmarks_then_follows_the_bus_without_an_engine(tmp_path: Path) -> None:
    svc = Service(Settings(database_url=f"sqlite:///{tmp_path / 'semmap.db'}", viewer=False))
    with svc.sessions.begin() as db:
        m = MapRow(name="floor", description="")
        db.add(m)
        db.flush()
        map_id = m.id
        db.add_all([_stored(map_id, 1, "confirmed", 1.0), _stored(map_id, 2, "retired", 3.0)])
    viewer = Viewer(svc, "127.0.0.1", free_port(), rate_hz=0.01)  # drawn below, not by its own thread
    try:
        viewer._refresh()
        assert _drawn(viewer) == {"/landmarks/1"}

        created = _landmark(3, LandmarkState.CONFIRMED, 5.0)
        svc.bus.publish({"type": "landmark", **event_json(LandmarkEvent(EventKind.CREATED, created, 5, 5), 42, map_id)})
        tentative = _landmark(-7, LandmarkState.TENTATIVE, 6.0)
        points = np.zeros((100, 3), np.float32)
        view = {"type": "view", "robot_id": "r1", "map_id": map_id, "T_map_camera": np.eye(4), "intrinsics": K,
                "color": np.zeros((48, 64, 3), np.uint8), "points": [points], "tentative": [tentative]}  # fmt: skip
        svc.bus.publish_local(view)
        viewer._refresh()
        assert _drawn(viewer) == {"/landmarks/1", "/landmarks/3", "/tentative/7", "/robots/r1", "/points"}

        retired = _landmark(1, LandmarkState.RETIRED, 1.0)
        svc.bus.publish({"type": "landmark", **event_json(LandmarkEvent(EventKind.RETIRED, retired, 6, 6), 1, map_id)})
        other_map = {"type": "landmark", **event_json(LandmarkEvent(EventKind.CREATED, created, 7, 7), 43, map_id + 1)}
        svc.bus.publish(other_map)
        goal = {"pose": {"position": {"x": 5.0, "y": 1.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
        svc.bus.publish({"type": "query", "map_id": map_id, "query": "bench", "goal": goal, "path": [[0, 0], [5, 1]]})
        viewer._refresh()
        assert {k for k in _drawn(viewer) if k.startswith("/landmarks/")} == {"/landmarks/3"}
        assert {"/goal", "/goal-path"} <= _drawn(viewer)
        assert svc._maps == {}, "the view made a map engine"
    finally:
        viewer.close()
        svc.close()
    assert not svc.bus.has_listeners
